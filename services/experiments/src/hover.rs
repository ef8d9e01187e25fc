//! Phase 6 — closed-loop hover: endurance over seeds in the 3 × 3 × 2.5 m room with every noise
//! source on, for the write-up's structure with its default and tuned horizontal-velocity mix
//! weight, the write-up's binary searches automated (on the mix weight, then on the velocity
//! time constant τh, both decided by endurance), and our stack. Runs in parallel on every core
//! in the in-process harness.
//!
//! Endurance is the hover time until the flight failed (wall or ceiling contact, crash, or out of
//! the hover band around the commanded height for 5 s: the summary's failure) or landed early
//! (low battery, lost flow), capped at the run length.

use crate::flight::Flight;
use crate::report::{Row, Section};
use crate::shard::{Backend, Job};
use crate::{plot, Ctx};
use anyhow::Result;
use flightctl::trace::Online;
use heightflow::Compensation;
use plant::{PlantOptions, Profile, Rig};
use quad_config::StackConfig;

/// A stack variant to fly.
#[derive(Debug, Clone)]
pub struct Variant {
    pub name: String,
    pub config: StackConfig,
    pub compensation: Compensation,
}

/// One of the write-up's parameter sets in `config/` (`writeup-default.toml`: the framework's
/// hover-lab values, its "default parameters"; `writeup-tuned.toml`: its final values), each
/// with the write-up's hover structure: velocity damping a = −v/τh only, flow compensated with
/// the raw gyro; none of what we added (position hold, thrust and torque trims, battery
/// compensation and landing, flow quality gating and outlier rejection, the range gate, the
/// lost-flow hold and landing).
pub fn writeup_set(base: &StackConfig, file: &str, extra: &[String]) -> Result<StackConfig> {
    let path =
        std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../config")).join(file);
    let mut sets = base.gains_file_overrides(&path)?;
    sets.extend(extra.iter().cloned());
    base.with_overrides(&sets)
}

/// The write-up's default parameters (`config/writeup-default.toml`) with the horizontal
/// velocity mix weight `mix` (on the measurement, the framework's form) and τh: what its binary
/// search varied.
pub fn writeup(base: &StackConfig, mix: f64, tau_h: f64) -> Result<Variant> {
    Ok(Variant {
        name: format!("write-up defaults, mix {mix:.2}, τh {tau_h:.2} s"),
        config: writeup_set(
            base,
            "writeup-default.toml",
            &[
                format!("hover.tau_velocity={tau_h}"),
                format!("height_flow.flow_mix={mix}"),
            ],
        )?,
        compensation: Compensation::Gyro,
    })
}

/// A parameter set of the write-up's as it is (`writeup-default.toml`, `writeup-tuned.toml`).
pub fn writeup_file(base: &StackConfig, name: &str, file: &str) -> Result<Variant> {
    Ok(Variant {
        name: name.into(),
        config: writeup_set(base, file, &[])?,
        compensation: Compensation::Gyro,
    })
}

/// Our stack as configured.
pub fn ours(base: &StackConfig) -> Variant {
    Variant {
        name: "ours".into(),
        config: base.clone(),
        compensation: heightflow::Estimator::new(base).compensation(),
    }
}

/// One endurance run (a sweep's outcome: [`crate::shard`]).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Endurance {
    pub seed: u64,
    /// Hover time until the flight failed or landed early, capped at the run length, s.
    pub hover_s: f64,
    /// How it ended: the summary's failure reason (`collision`, `crash`, `off_height`), its
    /// early landing (`low_battery`, `flow_lost`), or `full` (hovered the whole run).
    pub end: String,
    /// Largest true horizontal distance from the start during the hover, m.
    pub max_dist: f64,
    /// Largest horizontal distance from the lift-off point until the commanded height, m.
    pub takeoff_drift_m: f64,
    /// Lift-off to the commanded height, s (never reached: none).
    pub takeoff_climb_s: Option<f64>,
}

impl Endurance {
    pub fn full(&self, run_s: f64) -> bool {
        self.hover_s >= run_s
    }

    /// Hovered to the end or landed on low battery (no wall, crash or lost height).
    pub fn held(&self) -> bool {
        matches!(self.end.as_str(), "full" | "low_battery")
    }
}

/// Hovers `v` for `run_s` in the profile's room with noise; `trace` collects (t, distance) at
/// 10 Hz when given.
pub fn endurance(
    profile: &Profile,
    v: &Variant,
    seed: u64,
    run_s: f64,
    mut trace: Option<&mut Vec<(f64, f64)>>,
) -> Endurance {
    let cfg = v
        .config
        .with_overrides(&[format!("mission.hover_s={run_s}")])
        .expect("hover_s override");
    let mut f = Flight::new(
        profile.clone(),
        PlantOptions {
            seed,
            noise: true,
            rig: Rig::Free,
        },
        cfg,
        run_s + 10.0,
    );
    f.compensation = Some(v.compensation);
    let mut start = None;
    let mut max_dist: f64 = 0.0;
    let mut hover_start: Option<f64> = None;
    let mut score = Online::in_order();
    f.fly(|k| {
        score.attitude(&k.out.attitude);
        if let Some(h) = &k.out.height {
            score.height(h);
        }
        score.setpoint(&k.out.control.setpoint);
        score.motor(&k.out.pwm);
        score.truth(&k.frame.truth);
        let p = k.frame.truth.position;
        let s = *start.get_or_insert(p);
        let d = ((p[0] - s[0]).powi(2) + (p[1] - s[1]).powi(2)).sqrt();
        if k.t_hover >= 0.0 && k.out.control.setpoint.phase == ipc_types::phase::HOVER {
            hover_start.get_or_insert(k.t);
            max_dist = max_dist.max(d);
            if let Some(t) = trace.as_deref_mut() {
                if k.frame.truth.header.tick % 50 == 0 {
                    t.push((k.t_hover, d));
                }
            }
        }
    });
    let m = score.finish();
    // (without a failure, time out of the band is not endurance lost: the band is the
    // failure's, 5 s out of it)
    let (hover_s, end) = match (&m.failure, hover_start) {
        (Some(f), Some(t0)) => ((f.time_s - t0).clamp(0.0, run_s), f.reason.clone()),
        (Some(f), None) => (0.0, f.reason.clone()),
        (None, _) if matches!(m.end_reason.as_str(), "low_battery" | "flow_lost") => {
            (m.hover_phase_s, m.end_reason.clone())
        }
        (None, _) => (run_s, "full".to_string()),
    };
    Endurance {
        seed,
        hover_s: hover_s.min(run_s),
        end,
        max_dist,
        takeoff_drift_m: m.takeoff_drift_m,
        takeoff_climb_s: m.takeoff_climb_s,
    }
}

/// Endurance over `seeds` on `backend` (this machine's cores, or a Ray cluster), with a
/// progress bar; in the seeds' order.
pub fn sweep(
    profile: &Profile,
    v: &Variant,
    seeds: &[u64],
    run_s: f64,
    backend: &Backend,
    bar: bool,
) -> Result<Vec<Endurance>> {
    let jobs: Vec<Job> = seeds
        .iter()
        .map(|&s| Job::new(profile, v, s, run_s))
        .collect();
    crate::shard::run(&jobs, backend, &v.name, bar)
}

pub fn mean(e: &[Endurance]) -> f64 {
    e.iter().map(|x| x.hover_s).sum::<f64>() / e.len().max(1) as f64
}

/// Median of each run's largest distance from the start, m.
pub fn median_dist(e: &[Endurance]) -> f64 {
    let mut d: Vec<f64> = e.iter().map(|x| x.max_dist).collect();
    d.sort_by(f64::total_cmp);
    d.get(d.len() / 2).copied().unwrap_or(f64::NAN)
}

/// The write-up's binary search, automated: on [lo, hi], compare the score just below and above
/// the midpoint and keep the half that is better, `iters` times. Returns the chosen value and
/// the evaluated (value, score) pairs.
pub fn binary_search(
    mut lo: f64,
    mut hi: f64,
    iters: usize,
    mut score: impl FnMut(f64) -> f64,
) -> (f64, Vec<(f64, f64)>) {
    let mut log = Vec::new();
    for _ in 0..iters {
        let mid = 0.5 * (lo + hi);
        let d = 0.125 * (hi - lo);
        let (a, b) = (score(mid - d), score(mid + d));
        log.push((mid - d, a));
        log.push((mid + d, b));
        if a > b {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    (0.5 * (lo + hi), log)
}

fn survived(e: &[Endurance], run_s: f64) -> usize {
    e.iter().filter(|x| x.full(run_s)).count()
}

/// How the runs that did not last ended, e.g. `collision 12, off_height 3`.
fn endings(e: &[Endurance], run_s: f64) -> String {
    let mut counts: Vec<(String, usize)> = Vec::new();
    for x in e.iter().filter(|x| !x.full(run_s)) {
        match counts.iter_mut().find(|(k, _)| *k == x.end) {
            Some((_, n)) => *n += 1,
            None => counts.push((x.end.clone(), 1)),
        }
    }
    counts
        .iter()
        .map(|(k, n)| format!("{k} {n}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// One binary search of the write-up's: its score is the mean endurance, and where every
/// candidate lasts the same, less the mean largest distance (endurance decides; drift breaks
/// ties). Returns the value, the log, and whether endurance told the candidates apart.
#[allow(clippy::too_many_arguments)]
fn search(
    label: &str,
    range: (f64, f64),
    mut variant: impl FnMut(f64) -> Variant,
    profile: &Profile,
    seeds: &[u64],
    run_s: f64,
    backend: &Backend,
) -> Result<(f64, Vec<(f64, f64)>, bool)> {
    let mut endurances = Vec::new();
    let mut failed = None;
    let (x, log) = binary_search(range.0, range.1, 4, |m| {
        let e = match sweep(profile, &variant(m), seeds, run_s, backend, false) {
            Ok(e) => e,
            Err(e) => {
                failed.get_or_insert(e);
                return f64::NEG_INFINITY;
            }
        };
        let d = e.iter().map(|x| x.max_dist).sum::<f64>() / e.len() as f64;
        println!(
            "  {label} {m:.3}: mean endurance {:.1} s, mean largest distance {d:.2} m",
            mean(&e)
        );
        endurances.push(mean(&e));
        mean(&e) - d.min(1.0)
    });
    if let Some(e) = failed {
        return Err(e);
    }
    let decided = endurances.iter().any(|e| (e - endurances[0]).abs() > 0.5);
    Ok((x, log, decided))
}

pub fn run(ctx: &Ctx) -> Result<Section> {
    let profile = flightctl::load_profile(&ctx.vehicle)?;
    let base = crate::stack_config(ctx)?;
    let (n, run_s, search_s, search_n) = if ctx.quick {
        (4u64, 120.0, 60.0, 2u64)
    } else {
        (20, 600.0, 300.0, 6)
    };
    let seeds: Vec<u64> = (ctx.seed..ctx.seed + n).collect();
    let dir = ctx.out_dir.join("hover");
    std::fs::create_dir_all(&dir)?;

    // the write-up's binary searches: the mix weight (τh = 1 s), then τh with that mix
    let search_seeds: Vec<u64> = (ctx.seed + 1000..ctx.seed + 1000 + search_n).collect();
    println!(
        "phase 6 — hover on `{}`: {search_n}-seed binary searches ({search_s} s runs), mix weight then τh",
        ctx.vehicle
    );
    let (mix, log_mix, mix_decided) = search(
        "mix",
        (0.0, 0.95),
        |m| writeup(&base, m, 1.0).expect("variant"),
        &profile,
        &search_seeds,
        search_s,
        &ctx.backend,
    )?;
    let mix = (mix * 100.0).round() / 100.0;
    let (tau_h, log_tau, tau_decided) = search(
        "τh",
        (0.3, 3.0),
        |t| writeup(&base, mix, t).expect("variant"),
        &profile,
        &search_seeds,
        search_s,
        &ctx.backend,
    )?;
    let tau_h = (tau_h * 100.0).round() / 100.0;
    println!("  → mix weight {mix:.2} (write-up: 0.7), τh {tau_h:.2} s (write-up: 1 s)");
    let default = writeup_file(&base, "write-up defaults", "writeup-default.toml")?;
    let wu07 = writeup_file(&base, "write-up tuned", "writeup-tuned.toml")?;
    let tuned = writeup(&base, mix, tau_h)?;
    let us = ours(&base);

    println!(
        "phase 6 — hover endurance over {n} seeds, {run_s} s runs, room 3 × 3 × 2.5 m, noise on"
    );
    let mut results = Vec::new();
    for v in [&default, &wu07, &tuned, &us] {
        let e = sweep(&profile, v, &seeds, run_s, &ctx.backend, true)?;
        let mut hs: Vec<f64> = e.iter().map(|x| x.hover_s).collect();
        hs.sort_by(f64::total_cmp);
        println!(
            "  {:<30} mean {:>6.1} s  median {:>6.1} s  min {:>6.1} s  full {:>2}/{}  largest distance median {:.2} m, max {:.2} m",
            v.name,
            mean(&e),
            hs[hs.len() / 2],
            hs[0],
            survived(&e, run_s),
            n,
            median_dist(&e),
            e.iter().map(|x| x.max_dist).fold(0.0, f64::max)
        );
        results.push((v.clone(), e));
    }

    // figures: endurance per seed; distance from the start over time (first seed)
    let pts: Vec<Vec<(f64, f64)>> = results
        .iter()
        .map(|(_, e)| e.iter().map(|x| (x.seed as f64, x.hover_s)).collect())
        .collect();
    let f1 = dir.join("endurance.png");
    let names: Vec<String> = results.iter().map(|(v, _)| v.name.clone()).collect();
    plot::points(
        &f1,
        &format!(
            "Hover endurance per seed on `{}` (capped at {run_s:.0} s)",
            ctx.vehicle
        ),
        "seed",
        "hover until failure or early landing, s",
        &names
            .iter()
            .zip(&pts)
            .map(|(l, p)| plot::Series {
                label: l,
                points: p,
            })
            .collect::<Vec<_>>(),
    )?;
    let traces: Vec<Vec<(f64, f64)>> = results
        .iter()
        .map(|(v, _)| {
            let mut t = Vec::new();
            endurance(&profile, v, ctx.seed, run_s, Some(&mut t));
            t
        })
        .collect();
    let f2 = dir.join("distance.png");
    plot::lines(
        &f2,
        &format!(
            "True horizontal distance from the start on `{}` (seed {})",
            ctx.vehicle, ctx.seed
        ),
        "hover time, s",
        "distance, m",
        &names
            .iter()
            .zip(&traces)
            .map(|(l, p)| plot::Series {
                label: l,
                points: p,
            })
            .collect::<Vec<_>>(),
    )?;
    let f3 = dir.join("binary_search.png");
    let sorted = |log: &[(f64, f64)]| {
        let mut v = log.to_vec();
        v.sort_by(|a, b| a.0.total_cmp(&b.0));
        v
    };
    let (lm, lt) = (sorted(&log_mix), sorted(&log_tau));
    let lt_scaled: Vec<(f64, f64)> = lt.iter().map(|(t, s)| (t / 3.0, *s)).collect();
    plot::mixed(
        &f3,
        "The write-up's binary searches: mix weight, then τh",
        "mix weight; τh / 3 s",
        &format!("score: mean endurance ({search_s:.0} s runs) − mean largest distance"),
        &[
            (
                plot::Series {
                    label: "mix weight",
                    points: &lm,
                },
                plot::Style::Points,
            ),
            (
                plot::Series {
                    label: "τh / 3 s",
                    points: &lt_scaled,
                },
                plot::Style::Points,
            ),
        ],
    )?;

    let ours_s = |e: &[Endurance]| {
        let hovered: Vec<Endurance> = e.iter().filter(|x| x.hover_s > 0.0).cloned().collect();
        let dist = if hovered.is_empty() {
            "no seed reached the hover".to_string()
        } else {
            format!(
                "largest distance median {:.2} m over the {} that hovered",
                median_dist(&hovered),
                match hovered.len() {
                    1 => "1 seed".to_string(),
                    n => format!("{n} seeds"),
                }
            )
        };
        format!(
            "mean {:.1} s, {}/{} full {run_s:.0} s, {dist}",
            mean(e),
            survived(e, run_s),
            e.len(),
        )
    };
    let row = |label: &str, wu: &str, e: &[Endurance], comment: &str| Row {
        quantity: label.into(),
        writeup: wu.into(),
        ours: ours_s(e),
        comment: comment.into(),
    };
    let rows = vec![
        row(
            "hover endurance, default parameters",
            "≈ 5 s",
            &results[0].1,
            "config/writeup-default.toml: the framework's hover-lab values (angle 0.12 s, rate 0.04 s, mix 0.1 on the measurement, τh 1 s)",
        ),
        row(
            "hover endurance, write-up tuned",
            "≈ 30 s (mean)",
            &results[1].1,
            "config/writeup-tuned.toml: the write-up's final values (rate 0.035 s, angle 0.097 s, yaw rate 0.15 s, mix 0.7)",
        ),
        row(
            "hover endurance, our binary searches",
            "mix 0.7 by hand",
            &results[2].1,
            &format!("write-up defaults, searched: mix {mix:.2}, τh {tau_h:.2} s"),
        ),
        row(
            "hover endurance, our stack",
            "—",
            &results[3].1,
            "position hold, thrust and torque trims, battery compensation, flow gating",
        ),
    ];
    let text = hover_text(
        ctx,
        &results,
        run_s,
        n,
        (mix, mix_decided),
        (tau_h, tau_decided),
    );
    let figures = [f1, f2, f3]
        .iter()
        .map(|f| f.strip_prefix(&ctx.out_dir).unwrap_or(f).to_path_buf())
        .collect();
    Ok(Section {
        id: "hover".into(),
        title: format!("Phase 6 — hover (`{}`)", ctx.vehicle),
        rows,
        text,
        figures,
    })
}

/// The section's text, each claim chosen by the numbers.
fn hover_text(
    ctx: &Ctx,
    results: &[(Variant, Vec<Endurance>)],
    run_s: f64,
    n: u64,
    (mix, mix_decided): (f64, bool),
    (tau_h, tau_decided): (f64, bool),
) -> String {
    let mut t = format!(
        "Endurance = hover time until the flight failed (wall or ceiling contact, crash, or 5 s out \
of the {:.2} m band around the commanded height) or landed early (low battery, lost flow), capped \
at {run_s:.0} s, over {n} seeds in the 3 × 3 × 2.5 m room of the `{}` plant with every noise \
source on, flown in the in-process harness. The write-up's structure is velocity damping \
a = −v/τh with the raw gyro compensating the flow, and none of our additions. ",
        flightctl::trace::HOVER_BAND_M,
        ctx.vehicle
    );
    for (v, e) in results {
        let full = survived(e, run_s);
        if full == e.len() {
            t += &format!("{} lasts the full run in every seed (largest distance from the start: median {:.2} m). ", v.name, median_dist(e));
        } else {
            t += &format!(
                "{} lasts {:.1} s on average, the full run in {full} of {} seeds (the others: {}). ",
                v.name,
                mean(e),
                e.len(),
                endings(e, run_s)
            );
        }
    }
    t += &format!(
        "The binary search on the mix weight chose {mix:.2} ({}); the one on τh chose {tau_h:.2} s ({}). ",
        if mix_decided {
            "endurance told the candidates apart"
        } else {
            "every candidate lasted the same, so the drift term of the score decided"
        },
        if tau_decided {
            "endurance told the candidates apart"
        } else {
            "every candidate lasted the same, so the drift term decided"
        }
    );
    let (wu, wt) = (&results[0].1, &results[1].1);
    let walls = wu.iter().filter(|x| x.end == "collision").count();
    t += &format!(
        "The write-up's defaults last {:.1} s on average ({}: about 5 s; {walls} of {} end at a wall), \
the write-up's tuned values {:.1} s{}, {}{:.1}× the defaults' (the write-up: 6×). ",
        mean(wu),
        if (2.5..=10.0).contains(&mean(wu)) {
            "within 2.5–10 s of the write-up's"
        } else {
            "not within 2.5–10 s of the write-up's"
        },
        wu.len(),
        mean(wt),
        if survived(wt, run_s) == wt.len() {
            format!(" (the full {run_s:.0} s in every seed: the run's cap, not the tuning's limit)")
        } else {
            String::new()
        },
        if survived(wt, run_s) == wt.len() {
            "at least "
        } else {
            ""
        },
        mean(wt) / mean(wu).max(1e-9),
    );
    let us = &results[3].1;
    if survived(us, run_s) > survived(wu, run_s) {
        t += &format!(
            "Our stack lasts the full run in {} seeds against {} for the write-up's default structure.",
            survived(us, run_s),
            survived(wu, run_s)
        );
    } else if median_dist(us) < median_dist(wu) {
        t += &format!(
            "Both last equally often; ours drifts less (median largest distance {:.2} m against {:.2} m).",
            median_dist(us),
            median_dist(wu)
        );
    } else {
        t += &format!(
            "Ours does not do better here: {} full runs against {}, median largest distance {:.2} m against {:.2} m.",
            survived(us, run_s),
            survived(wu, run_s),
            median_dist(us),
            median_dist(wu)
        );
    }
    t.push('\n');
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn binary_search_finds_the_peak_of_a_unimodal_score() {
        let (x, log) = binary_search(0.0, 1.0, 8, |m| -(m - 0.7f64).powi(2));
        assert!((x - 0.7).abs() < 0.01, "{x}");
        assert_eq!(log.len(), 16);
    }

    /// The write-up's story on its simulator: its defaults spiral into a wall within a minute,
    /// and its lever alone, the velocity mix weight 0.1 → 0.7, makes the same set hold.
    #[test]
    fn on_writeup_the_defaults_spiral_into_a_wall_and_the_mix_weight_holds_them() {
        let profile = Profile::named("writeup").unwrap();
        let vehicle = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../reports/writeup/vehicle.toml"
        );
        let gains = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/gains.toml");
        let base = StackConfig::load(vehicle.as_ref(), gains.as_ref()).unwrap();
        let seeds = [21, 22, 23, 24];
        let fly = |mix: f64| {
            sweep(
                &profile,
                &writeup(&base, mix, 1.0).unwrap(),
                &seeds,
                60.0,
                &Backend::Local,
                false,
            )
            .unwrap()
        };
        for x in fly(0.1) {
            assert_eq!(x.end, "collision", "{x:?}");
            assert!(x.hover_s < 40.0, "{x:?}");
        }
        for x in fly(0.7) {
            assert_eq!(x.end, "full", "{x:?}");
        }
    }

    #[test]
    fn our_stack_hovers_120_s_in_four_seeds_and_the_writeup_structure_drifts_further() {
        let profile = Profile::course();
        let base = StackConfig::defaults();
        let seeds = [11, 12, 13, 14];
        let e = sweep(
            &profile,
            &ours(&base),
            &seeds,
            120.0,
            &Backend::Local,
            false,
        )
        .unwrap();
        for x in &e {
            assert_eq!(x.end, "full", "{x:?}");
            assert!(x.max_dist < 0.6, "{x:?}");
        }
        let w = sweep(
            &profile,
            &writeup(&base, 0.7, 1.0).unwrap(),
            &seeds,
            120.0,
            &Backend::Local,
            false,
        )
        .unwrap();
        let worst_ours = e.iter().map(|x| x.max_dist).fold(0.0, f64::max);
        let worst_wu = w.iter().map(|x| x.max_dist).fold(0.0, f64::max);
        assert!(worst_wu > worst_ours, "{worst_wu} vs {worst_ours}");
    }
}
