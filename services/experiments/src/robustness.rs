//! `experiment robustness`: how far the stack's hold reaches. Our stack hovers `run_s` on the
//! `course` plant over a grid of model errors (the config's mass and κ off the vehicle's, not
//! re-identified) and of a world that fights back (a steady wind, a centre-of-mass offset), each
//! cell over several seeds, in the harness on every core. Two planes of the grid: mass error ×
//! κ error in still air with the CoM centred, and wind × CoM offset with the config right. The
//! heat maps show the share of seeds that held the whole run; the section states the envelope
//! in which every seed did.

use crate::hover::{self, Endurance, Variant};
use crate::report::Section;
use crate::shard::{Backend, Job};
use crate::{plot, Ctx};
use anyhow::Result;
use plant::Profile;
use quad_config::StackConfig;

/// One cell of the grid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cell {
    /// Config error of the mass and κ: config = truth × (1 + error).
    pub mass_err: f64,
    pub kappa_err: f64,
    /// Steady wind along x, m/s.
    pub wind: f64,
    /// Centre-of-mass offset along x, m.
    pub com: f64,
}

/// A cell's outcome over its seeds.
#[derive(Debug, Clone)]
pub struct Outcome {
    pub cell: Cell,
    pub runs: Vec<Endurance>,
}

impl Outcome {
    /// Share of seeds that hovered the whole run.
    pub fn held(&self, run_s: f64) -> f64 {
        self.runs.iter().filter(|e| e.full(run_s)).count() as f64 / self.runs.len() as f64
    }
    pub fn max_dist(&self) -> f64 {
        self.runs.iter().map(|e| e.max_dist).fold(0.0, f64::max)
    }
}

/// The plant and the stack of a cell: the truth profile with its wind and CoM offset, the
/// config with its mass and κ errors.
pub fn setup(truth: &Profile, base: &StackConfig, c: &Cell) -> Result<(Profile, Variant)> {
    let mut p = truth.clone();
    p.air.wind = [c.wind, 0.0, 0.0];
    p.body.com_offset = [c.com, 0.0, 0.0];
    p.check()
        .map_err(|e| anyhow::anyhow!("robustness cell {c:?}: {e}"))?;
    let cfg = base.with_overrides(&[
        format!("vehicle.mass={:e}", base.vehicle.mass * (1.0 + c.mass_err)),
        format!(
            "vehicle.kappa={:e}",
            base.vehicle.kappa * (1.0 + c.kappa_err)
        ),
    ])?;
    Ok((p, hover::ours(&cfg)))
}

/// Flies every cell over `seeds` on `backend` (this machine's cores, or a Ray cluster).
pub fn fly(
    truth: &Profile,
    base: &StackConfig,
    cells: &[Cell],
    seeds: &[u64],
    run_s: f64,
    backend: &Backend,
    bar: bool,
) -> Result<Vec<Outcome>> {
    let setups = cells
        .iter()
        .map(|c| setup(truth, base, c))
        .collect::<Result<Vec<_>>>()?;
    let jobs: Vec<Job> = setups
        .iter()
        .flat_map(|(p, v)| seeds.iter().map(move |&s| Job::new(p, v, s, run_s)))
        .collect();
    let mut done = crate::shard::run(&jobs, backend, "robustness grid", bar)?.into_iter();
    Ok(cells
        .iter()
        .map(|c| Outcome {
            cell: *c,
            runs: done.by_ref().take(seeds.len()).collect(),
        })
        .collect())
}

/// The largest symmetric range ±r of the grid's values of `axis` around 0 within which every
/// cell of the plane held in every seed (with the other axis of the plane anywhere in its own
/// such range). `None` when even the nominal cell did not hold.
fn envelope(out: &[Outcome], run_s: f64, key: impl Fn(&Cell) -> f64) -> Option<f64> {
    let mut values: Vec<f64> = out.iter().map(|o| key(&o.cell).abs()).collect();
    values.sort_by(f64::total_cmp);
    values.dedup();
    let mut best = None;
    for r in values {
        let inside: Vec<&Outcome> = out
            .iter()
            .filter(|o| key(&o.cell).abs() <= r + 1e-12)
            .collect();
        if inside.iter().all(|o| o.held(run_s) >= 1.0) {
            best = Some(r);
        } else {
            break;
        }
    }
    best
}

pub fn run(ctx: &Ctx) -> Result<Section> {
    let truth = Profile::named("course")?;
    let base = StackConfig::load_dir(&ctx.config_dir)?;
    let (errs, winds, coms, n, run_s): (Vec<f64>, Vec<f64>, Vec<f64>, u64, f64) = if ctx.quick {
        (
            vec![-0.2, 0.0, 0.2],
            vec![0.0, 1.0],
            vec![0.0, 0.006],
            2,
            60.0,
        )
    } else {
        (
            vec![-0.3, -0.2, -0.1, 0.0, 0.1, 0.2, 0.3],
            vec![0.0, 0.5, 1.0, 1.5, 2.0],
            vec![0.0, 0.003, 0.006, 0.009, 0.012],
            5,
            600.0,
        )
    };
    let seeds: Vec<u64> = (ctx.seed..ctx.seed + n).collect();
    let plane_a: Vec<Cell> = errs
        .iter()
        .flat_map(|&m| {
            errs.iter().map(move |&k| Cell {
                mass_err: m,
                kappa_err: k,
                wind: 0.0,
                com: 0.0,
            })
        })
        .collect();
    let plane_b: Vec<Cell> = winds
        .iter()
        .flat_map(|&w| {
            coms.iter().map(move |&c| Cell {
                mass_err: 0.0,
                kappa_err: 0.0,
                wind: w,
                com: c,
            })
        })
        .collect();
    println!(
        "robustness — our stack on `course`, {} + {} cells × {n} seeds × {run_s} s, {} workers",
        plane_a.len(),
        plane_b.len(),
        crate::workers()
    );
    let a = fly(&truth, &base, &plane_a, &seeds, run_s, &ctx.backend, true)?;
    let b = fly(&truth, &base, &plane_b, &seeds, run_s, &ctx.backend, true)?;
    // one error at a time, ±20 %, over more seeds
    let many: Vec<u64> = (ctx.seed..ctx.seed + if ctx.quick { 2 } else { 20 }).collect();
    let singles: Vec<Cell> = [(0.2, 0.0), (-0.2, 0.0), (0.0, 0.2), (0.0, -0.2)]
        .iter()
        .map(|&(m, k)| Cell {
            mass_err: m,
            kappa_err: k,
            wind: 0.0,
            com: 0.0,
        })
        .collect();
    let single = fly(&truth, &base, &singles, &many, run_s, &ctx.backend, true)?;
    let dir = ctx.out_dir.join("robustness");
    std::fs::create_dir_all(&dir)?;
    let pct = |x: f64| format!("{:+.0} %", x * 100.0);
    let f1 = dir.join("mass_kappa.png");
    plot::heatmap(
        &f1,
        &format!("Seeds that held {run_s:.0} s: config mass and κ off the vehicle's"),
        "config κ error",
        "config mass error",
        &errs.iter().map(|e| pct(*e)).collect::<Vec<_>>(),
        &errs.iter().map(|e| pct(*e)).collect::<Vec<_>>(),
        &|xi, yi| {
            a.iter()
                .find(|o| o.cell.kappa_err == errs[xi] && o.cell.mass_err == errs[yi])
                .map(|o| o.held(run_s))
                .unwrap_or(f64::NAN)
        },
    )?;
    let f2 = dir.join("wind_com.png");
    plot::heatmap(
        &f2,
        &format!("Seeds that held {run_s:.0} s: steady wind and centre-of-mass offset"),
        "wind along x, m/s",
        "CoM offset along x, mm",
        &winds.iter().map(|w| format!("{w:.1}")).collect::<Vec<_>>(),
        &coms
            .iter()
            .map(|c| format!("{:.0}", c * 1e3))
            .collect::<Vec<_>>(),
        &|xi, yi| {
            b.iter()
                .find(|o| o.cell.wind == winds[xi] && o.cell.com == coms[yi])
                .map(|o| o.held(run_s))
                .unwrap_or(f64::NAN)
        },
    )?;
    for o in a.iter().chain(&b) {
        let c = o.cell;
        println!(
            "  mass {:>5} κ {:>5} wind {:.1} m/s CoM {:>4.1} mm: held {:>3.0} %  largest distance {:.2} m",
            pct(c.mass_err),
            pct(c.kappa_err),
            c.wind,
            c.com * 1e3,
            o.held(run_s) * 100.0,
            o.max_dist()
        );
    }
    let env_m = envelope(&a, run_s, |c| c.mass_err.abs().max(c.kappa_err.abs()));
    let still: Vec<Outcome> = b.iter().filter(|o| o.cell.com == 0.0).cloned().collect();
    let centred: Vec<Outcome> = b.iter().filter(|o| o.cell.wind == 0.0).cloned().collect();
    let env_w = envelope(&still, run_s, |c| c.wind);
    let env_c = envelope(&centred, run_s, |c| c.com);
    let mut s = Section::new(
        "robustness",
        "Robustness — the envelope of our stack's hold",
    );
    let held_single: usize = single
        .iter()
        .map(|o| o.runs.iter().filter(|e| e.full(run_s)).count())
        .sum();
    let runs_single: usize = single.iter().map(|o| o.runs.len()).sum();
    let worst_single = single.iter().map(|o| o.max_dist()).fold(0.0, f64::max);
    for o in &single {
        println!(
            "  ±20 % check: mass {} κ {}: held {}/{}, largest distance {:.2} m",
            pct(o.cell.mass_err),
            pct(o.cell.kappa_err),
            o.runs.iter().filter(|e| e.full(run_s)).count(),
            o.runs.len(),
            o.max_dist()
        );
    }
    s.row(
        "config mass or κ off by ±20 %",
        "—",
        format!("held {held_single}/{runs_single} ({} seeds × 4 errors)", many.len()),
        &format!(
            "one error at a time, {run_s:.0} s at the commanded height; largest distance {worst_single:.2} m"
        ),
    );
    let state = |x: Option<f64>, f: &dyn Fn(f64) -> String| match x {
        Some(v) => f(v),
        None => "not even the nominal cell held".into(),
    };
    s.row(
        "config mass and κ error held",
        "—",
        state(env_m, &|v| format!("±{:.0} % (both at once)", v * 100.0)),
        &format!("every seed held {run_s:.0} s in every cell within it; still air, CoM centred"),
    );
    s.row(
        "steady wind held",
        "—",
        state(env_w, &|v| format!("up to {v:.1} m/s")),
        "CoM centred, config right (the heat map has the combinations)",
    );
    s.row(
        "centre-of-mass offset held",
        "—",
        state(env_c, &|v| format!("up to {:.0} mm", v * 1e3)),
        "still air, config right (the heat map has the combinations)",
    );
    let failed: Vec<String> = a
        .iter()
        .chain(&b)
        .filter(|o| o.held(run_s) < 1.0)
        .map(|o| {
            let c = o.cell;
            let ends: Vec<&str> = o
                .runs
                .iter()
                .filter(|e| !e.full(run_s))
                .map(|e| e.end.as_str())
                .collect();
            format!(
                "mass {}, κ {}, wind {:.1} m/s, CoM {:.0} mm: {}/{} held ({})",
                pct(c.mass_err),
                pct(c.kappa_err),
                c.wind,
                c.com * 1e3,
                o.runs.iter().filter(|e| e.full(run_s)).count(),
                o.runs.len(),
                ends.join(", ")
            )
        })
        .collect();
    s.text = format!(
        "Our stack hovered {run_s:.0} s on the `course` plant, over {n} seeds per cell, flown in the \
         in-process harness on {} threads. Plane 1: the config's mass and κ off the vehicle's by the \
         grid's errors (nothing re-identified), still air, the CoM centred. Plane 2: a steady wind \
         along x (through the rotor drag) and a CoM offset along x, the config right. A cell holds \
         when every seed hovered the whole run (no contact, no crash, never 5 s out of the {:.2} m \
         band around the commanded height). {}\n",
        crate::workers(),
        flightctl::trace::HOVER_BAND_M,
        if failed.is_empty() {
            "Every cell of the grid held.".to_string()
        } else {
            format!("The cells that did not hold: {}.", failed.join("; "))
        }
    );
    s.figures = [f1, f2]
        .iter()
        .map(|f| f.strip_prefix(&ctx.out_dir).unwrap_or(f).to_path_buf())
        .collect();
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn outcome(c: Cell, held: bool) -> Outcome {
        Outcome {
            cell: c,
            runs: vec![Endurance {
                seed: 1,
                hover_s: if held { 10.0 } else { 3.0 },
                end: if held {
                    "full".into()
                } else {
                    "collision".into()
                },
                max_dist: 0.1,
                takeoff_drift_m: 0.0,
                takeoff_climb_s: None,
            }],
        }
    }

    #[test]
    fn the_envelope_is_the_largest_range_in_which_every_cell_held() {
        let cell = |w: f64| Cell {
            mass_err: 0.0,
            kappa_err: 0.0,
            wind: w,
            com: 0.0,
        };
        let out = vec![
            outcome(cell(0.0), true),
            outcome(cell(0.5), true),
            outcome(cell(1.0), false),
            outcome(cell(1.5), true),
        ];
        assert_eq!(envelope(&out, 10.0, |c| c.wind), Some(0.5));
        let none = vec![outcome(cell(0.0), false)];
        assert_eq!(envelope(&none, 10.0, |c| c.wind), None);
    }
}
