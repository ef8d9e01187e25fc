//! `experiment fleet`: every vehicle, not just ours. For each vehicle of the Crazyflie-class
//! family (`plant::family`, `--vehicle family:N`) a config that holds only what a user can weigh
//! and measure (the mass from a scale, the arm length from a ruler, the inertia estimated from
//! both as the course vehicle's scaled by m·l²; everything else the shipped config's), then
//! `identify` into it (PWM map, κ and thrust curve, motor lag, supply voltage), then the hover
//! mission over seeds in the vehicle's own world (each seed another unit off its line), on every
//! core. The table and figures: endurance, largest distance and take-off drift against the
//! vehicle's properties, the identification's errors, and the envelope in which the stack held.
//!
//! The plant's truth is read here only to score (identification errors, the drawn properties
//! on the figures' axes); the stack flies on the config identify wrote.

use crate::identify::{self, Identified};
use crate::plot::{self, Series, Style};
use crate::report::Section;
use crate::shard::{Backend, Job};
use crate::Ctx;
use anyhow::{Context, Result};
use plant::family::Member;
use plant::spread::Imperfections;
use plant::Profile;
use quad_config::StackConfig;
use std::path::{Path, PathBuf};

/// The seed of the unit the identification runs on (the flights fly units `seeds`).
const ID_SEED: u64 = 1;

/// The identification's errors on one vehicle, relative.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct IdErrors {
    /// Largest error of the rotor speed the identified PWM map gives, over PWM 60..255.
    pub pwm_map: f64,
    pub kappa: f64,
    /// Largest of the errors spinning up and down.
    pub motor_lag: f64,
}

/// One flight of one vehicle: the hover's endurance run, its take-off included.
pub type Run = crate::hover::Endurance;

/// One vehicle of the fleet.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Vehicle {
    pub member: Member,
    pub id_err: IdErrors,
    pub identified: [f64; 5],
    /// What its config flies: the roll rate loop's time constant and the motor lag the loops
    /// see (the mixer's target where that is faster), s.
    pub tau_rate_s: f64,
    pub lag_seen_s: f64,
    pub runs: Vec<Run>,
}

/// The config a user of vehicle `m` starts from: the shipped vehicle.toml with the mass (a
/// scale), the arm length (a ruler) and the inertia estimated from both.
pub fn measured_vehicle(base: &str, m: &Member) -> Result<String> {
    let s = (m.mass / 0.032) * (m.arm_length / 0.033).powi(2);
    identify::set_keys(
        base,
        &[
            ("mass", format!("{:.5}", m.mass)),
            ("arm_length", format!("{:.5}", m.arm_length)),
            (
                "inertia",
                format!(
                    "[{:.3e}, {:.3e}, {:.3e}]",
                    16.0e-6 * s,
                    16.0e-6 * s,
                    29.0e-6 * s
                ),
            ),
        ],
    )
}

/// The identification's errors against vehicle `p`'s unit `seed` (its own κ and lag spread).
pub fn id_errors(p: &Profile, seed: u64, id: &Identified) -> IdErrors {
    let unit = Imperfections::draw(p, seed);
    let kappa = unit.kappa.iter().sum::<f64>() / 4.0;
    let tau = |k: usize| unit.tau.iter().map(|t| t[k]).sum::<f64>() / 4.0;
    let pwm_map = (0..=39)
        .map(|i| 60.0 + 195.0 * i as f64 / 39.0)
        .map(|pwm| {
            let truth = p.omega_from_pwm(pwm);
            let idd = (pwm - id.pwm_offset) / id.pwm_slope;
            ((idd - truth) / truth).abs()
        })
        .fold(0.0, f64::max);
    IdErrors {
        pwm_map,
        kappa: (id.kappa / kappa - 1.0).abs(),
        motor_lag: (id.motor_tau_up / tau(0) - 1.0)
            .abs()
            .max((id.motor_tau_down / tau(1) - 1.0).abs()),
    }
}

/// Identifies vehicle `index` from its measured config into `dir` (vehicle.toml and the shipped
/// gains.toml); returns the identification and the loaded config.
pub fn identify_into(
    index: u64,
    shipped: &Path,
    dir: &Path,
    quick: bool,
) -> Result<(Identified, StackConfig)> {
    let profile = plant::family::profile(index)?;
    let base = read_shipped_vehicle(shipped)?;
    let measured = measured_vehicle(&base, &Member::draw(index))?;
    identify_profile_into(
        &profile,
        &measured,
        &format!("family:{index}"),
        shipped,
        dir,
        quick,
    )
}

fn read_shipped_vehicle(shipped: &Path) -> Result<String> {
    std::fs::read_to_string(shipped.join("vehicle.toml"))
        .with_context(|| format!("reading {}", shipped.join("vehicle.toml").display()))
}

/// Identifies the vehicle of `profile` (unit [`ID_SEED`]) from the vehicle.toml text `measured`
/// into `dir`, with the shipped gains.toml beside it; the identification and the loaded config.
pub fn identify_profile_into(
    profile: &Profile,
    measured: &str,
    label: &str,
    shipped: &Path,
    dir: &Path,
    quick: bool,
) -> Result<(Identified, StackConfig)> {
    let cfg0: quad_config::Vehicle = quad_config::parse_toml(measured, "measured vehicle.toml")?;
    let id = identify::identify(profile, cfg0.mass, cfg0.gravity, ID_SEED, quick);
    std::fs::create_dir_all(dir)?;
    identify::write_vehicle(measured, &id, label, &dir.join("vehicle.toml"))?;
    std::fs::copy(shipped.join("gains.toml"), dir.join("gains.toml"))
        .with_context(|| format!("copying gains.toml into {}", dir.display()))?;
    let cfg = StackConfig::load_dir(dir)?;
    Ok((id, cfg))
}

/// `mismatch` (the published Crazyflie identification) in still air, and its body, motors,
/// aerodynamics and battery in `indoor`'s room, air, spreads, sensors and faults.
pub fn mismatch_worlds() -> Result<[(&'static str, Profile); 2]> {
    let m = Profile::named("mismatch")?;
    let mut air = Profile::named("indoor")?;
    air.body = m.body.clone();
    air.motor = m.motor.clone();
    air.aero = m.aero.clone();
    air.battery = m.battery.clone();
    Ok([("still air", m), ("`indoor`'s air", air)])
}

/// One world of [`mismatch_worlds`] flown on the shipped config and on the one identified on
/// the vehicle.
#[derive(Debug, Clone, serde::Serialize)]
pub struct MismatchWorld {
    pub world: String,
    pub shipped: Vec<Run>,
    pub identified: Vec<Run>,
}

/// `mismatch` on the shipped config and on its own identified one, in both worlds, over `seeds`.
pub fn mismatch_check(
    shipped: &Path,
    dir: &Path,
    seeds: &[u64],
    run_s: f64,
    quick_id: bool,
    backend: &Backend,
) -> Result<Vec<MismatchWorld>> {
    let worlds = mismatch_worlds()?;
    let base = StackConfig::load_dir(shipped)?;
    let (_, own) = identify_profile_into(
        &worlds[0].1,
        &read_shipped_vehicle(shipped)?,
        "mismatch",
        shipped,
        dir,
        quick_id,
    )?;
    let mut jobs = vec![];
    for (_, p) in &worlds {
        for cfg in [&base, &own] {
            let v = crate::hover::ours(cfg);
            jobs.extend(seeds.iter().map(|&s| Job::new(p, &v, s, run_s)));
        }
    }
    let runs = crate::shard::run(&jobs, backend, "mismatch hover", true)?;
    let n = seeds.len();
    Ok(worlds
        .iter()
        .enumerate()
        .map(|(w, (name, _))| MismatchWorld {
            world: name.to_string(),
            shipped: runs[2 * w * n..(2 * w + 1) * n].to_vec(),
            identified: runs[(2 * w + 1) * n..(2 * w + 2) * n].to_vec(),
        })
        .collect())
}

/// The fleet: `vehicles` identified (on this machine) and flown over `seeds` for `run_s` (on
/// `backend`).
#[allow(clippy::too_many_arguments)]
pub fn fleet(
    shipped: &Path,
    configs: &Path,
    vehicles: &[u64],
    seeds: &[u64],
    run_s: f64,
    quick_id: bool,
    backend: &Backend,
    bar: bool,
) -> Result<Vec<Vehicle>> {
    let ids = crate::parallel(vehicles, "identify", bar, |&n| {
        identify_into(n, shipped, &configs.join(format!("family_{n}")), quick_id)
    });
    let ids: Vec<(Identified, StackConfig)> = ids.into_iter().collect::<Result<_>>()?;
    let profiles: Vec<Profile> = vehicles
        .iter()
        .map(|&n| plant::family::profile(n))
        .collect::<Result<_>>()?;
    let jobs: Vec<(usize, u64)> = (0..vehicles.len())
        .flat_map(|v| seeds.iter().map(move |s| (v, *s)))
        .collect();
    let flights: Vec<Job> = jobs
        .iter()
        .map(|&(v, seed)| Job::new(&profiles[v], &crate::hover::ours(&ids[v].1), seed, run_s))
        .collect();
    let runs = crate::shard::run(&flights, backend, "fleet hover", bar)?;
    Ok(vehicles
        .iter()
        .enumerate()
        .map(|(v, &n)| {
            let id = &ids[v].0;
            let gains = ids[v].1.attitude_gains();
            Vehicle {
                member: Member::draw(n),
                id_err: id_errors(&profiles[v], ID_SEED, id),
                identified: [
                    id.pwm_offset,
                    id.pwm_slope,
                    id.kappa,
                    id.motor_tau_up,
                    id.motor_tau_down,
                ],
                tau_rate_s: gains.tau_rate[0],
                lag_seen_s: gains.motor_tau,
                runs: jobs
                    .iter()
                    .zip(&runs)
                    .filter(|((j, _), _)| *j == v)
                    .map(|(_, r)| r.clone())
                    .collect(),
            }
        })
        .collect())
}

/// The q-quantile (0..1) of `x` (nearest rank); NaN for none.
pub fn quantile(x: &[f64], q: f64) -> f64 {
    let mut v: Vec<f64> = x.iter().copied().filter(|v| v.is_finite()).collect();
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let i = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1;
    v[i]
}

/// The range of a property over the vehicles every run of which held.
fn held_range(fleet: &[Vehicle], f: impl Fn(&Member) -> f64) -> (f64, f64) {
    fleet
        .iter()
        .filter(|v| v.runs.iter().all(Run::held))
        .map(|v| f(&v.member))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| {
            (lo.min(x), hi.max(x))
        })
}

pub fn run(ctx: &Ctx) -> Result<Section> {
    let (n, n_seeds, run_s) = if ctx.quick {
        (6, 2, 60.0)
    } else {
        (100, 3, 600.0)
    };
    let vehicles: Vec<u64> = (0..n).collect();
    let seeds: Vec<u64> = (ctx.seed..ctx.seed + n_seeds).collect();
    let dir = ctx.out_dir.join("fleet");
    std::fs::create_dir_all(&dir)?;
    let configs = std::env::temp_dir().join(format!("quad-fleet-{}", std::process::id()));
    println!(
        "fleet — {n} vehicles of the family, identified, then {n_seeds} seeds × {run_s} s each, {} workers",
        crate::workers()
    );
    let t0 = std::time::Instant::now();
    let fl = fleet(
        &ctx.config_dir,
        &configs,
        &vehicles,
        &seeds,
        run_s,
        false,
        &ctx.backend,
        true,
    )?;
    let wall = t0.elapsed().as_secs_f64();
    let (m_seeds, m_run_s) = if ctx.quick {
        ((ctx.seed..ctx.seed + 3).collect::<Vec<u64>>(), 60.0)
    } else {
        ((ctx.seed..ctx.seed + 20).collect(), 600.0)
    };
    println!(
        "mismatch — on the shipped config and on its own identified one, {} seeds × {m_run_s} s, still air and indoor's",
        m_seeds.len()
    );
    let mm = mismatch_check(
        &ctx.config_dir,
        &configs.join("mismatch"),
        &m_seeds,
        m_run_s,
        false,
        &ctx.backend,
    )?;
    let _ = std::fs::remove_dir_all(&configs);
    let mut section = report(ctx, &dir, &fl, &seeds, run_s, wall)?;
    mismatch_rows(&mut section, &mm, m_run_s);
    std::fs::write(dir.join("fleet.json"), serde_json::to_string_pretty(&fl)?)?;
    std::fs::write(
        dir.join("mismatch.json"),
        serde_json::to_string_pretty(&mm)?,
    )?;
    Ok(section)
}

/// The rows of [`mismatch_check`]: per world, how many runs held and their largest distances
/// on each config, and whether its own config flew it no worse (by the median distance).
fn mismatch_rows(s: &mut Section, mm: &[MismatchWorld], run_s: f64) {
    let sum = |r: &[Run]| {
        let d: Vec<f64> = r.iter().map(|r| r.max_dist).collect();
        (
            r.iter().filter(|r| r.held()).count(),
            quantile(&d, 0.5),
            quantile(&d, 1.0),
        )
    };
    for w in mm {
        let (sh, sd, sx) = sum(&w.shipped);
        let (ih, id, ix) = sum(&w.identified);
        let n = w.shipped.len();
        s.row(
            &format!("`mismatch`, {}: its own identified config", w.world),
            "—",
            format!(
                "{ih}/{n} held, largest distance median {id:.2} m, max {ix:.2} m (shipped config: \
                 {sh}/{n}, median {sd:.2} m, max {sx:.2} m)"
            ),
            &format!(
                "{n} seeds × {run_s:.0} s, held: to the end or a low-battery landing; its own \
                 config flies it {} than the shipped one (median largest distance)",
                if id <= sd { "no worse" } else { "worse" }
            ),
        );
    }
}

fn report(
    ctx: &Ctx,
    dir: &Path,
    fl: &[Vehicle],
    seeds: &[u64],
    run_s: f64,
    wall: f64,
) -> Result<Section> {
    let runs: Vec<(&Vehicle, &Run)> = fl
        .iter()
        .flat_map(|v| v.runs.iter().map(move |r| (v, r)))
        .collect();
    let total = runs.len();
    let held = runs.iter().filter(|(_, r)| r.held()).count();
    let contact = runs
        .iter()
        .filter(|(_, r)| matches!(r.end.as_str(), "collision" | "crash"))
        .count();
    let dists: Vec<f64> = runs.iter().map(|(_, r)| r.max_dist).collect();
    let drifts: Vec<f64> = runs.iter().map(|(_, r)| r.takeoff_drift_m).collect();
    let worst = |f: fn(&IdErrors) -> f64| fl.iter().map(|v| f(&v.id_err)).fold(0.0, f64::max);
    let (e_pwm, e_k, e_tau) = (
        worst(|e| e.pwm_map),
        worst(|e| e.kappa),
        worst(|e| e.motor_lag),
    );
    for v in fl {
        let m = &v.member;
        println!(
            "  family:{:<3} m {:4.1} g  l {:4.1} mm  κ {:.2e}  τ {:3.0}/{:3.0} ms  k {:.3}  T/W {:.2} | id err pwm {:.2} % κ {:.2} % τ {:.2} % | flies τ_rate {:.0} ms on a {:.0} ms lag | {}",
            m.index,
            m.mass * 1e3,
            m.arm_length * 1e3,
            m.kappa,
            m.tau_up * 1e3,
            m.tau_down * 1e3,
            m.yaw_torque_ratio,
            m.thrust_to_weight,
            v.id_err.pwm_map * 100.0,
            v.id_err.kappa * 100.0,
            v.id_err.motor_lag * 100.0,
            v.tau_rate_s * 1e3,
            v.lag_seen_s * 1e3,
            v.runs
                .iter()
                .map(|r| format!(
                    "{} {:.0} s d {:.2} to {:.2}",
                    r.end, r.hover_s, r.max_dist, r.takeoff_drift_m
                ))
                .collect::<Vec<_>>()
                .join("; ")
        );
    }
    println!("  fleet wall time {wall:.0} s");

    // figures: each run against its vehicle's properties
    let pts = |x: fn(&Member) -> f64, y: fn(&Run) -> f64, ok: bool| -> Vec<(f64, f64)> {
        runs.iter()
            .filter(|(_, r)| r.held() == ok)
            .map(|(v, r)| (x(&v.member), y(r)))
            .collect()
    };
    let figure = |name: &str,
                  title: &str,
                  xl: &str,
                  yl: &str,
                  x: fn(&Member) -> f64,
                  y: fn(&Run) -> f64|
     -> Result<PathBuf> {
        let (a, b) = (pts(x, y, true), pts(x, y, false));
        let p = dir.join(name);
        plot::points(
            &p,
            title,
            xl,
            yl,
            &[
                Series {
                    label: "held",
                    points: &a,
                },
                Series {
                    label: "did not hold",
                    points: &b,
                },
            ],
        )?;
        Ok(p)
    };
    let f1 = figure(
        "fleet_distance_lag.png",
        "Largest distance from the start against the motor lag",
        "motor lag spinning up [ms]",
        "largest horizontal distance [m]",
        |m| m.tau_up * 1e3,
        |r| r.max_dist,
    )?;
    let f2 = figure(
        "fleet_takeoff_mass.png",
        "Take-off drift (lift-off to the commanded height) against the mass",
        "mass [g]",
        "take-off horizontal drift [m]",
        |m| m.mass * 1e3,
        |r| r.takeoff_drift_m,
    )?;
    let f3 = figure(
        "fleet_endurance_mass.png",
        "Endurance against the mass (heavier vehicles land on low battery)",
        "mass [g]",
        "hover time in the band [s]",
        |m| m.mass * 1e3,
        |r| r.hover_s,
    )?;
    let f4 = figure(
        "fleet_distance_yaw.png",
        "Largest distance against the yaw torque ratio (the config keeps 0.01 m)",
        "yaw torque / thrust [m]",
        "largest horizontal distance [m]",
        |m| m.yaw_torque_ratio,
        |r| r.max_dist,
    )?;
    let errs: Vec<[(f64, f64); 3]> = fl
        .iter()
        .map(|v| {
            let i = v.member.index as f64;
            [
                (i, v.id_err.pwm_map * 100.0),
                (i, v.id_err.kappa * 100.0),
                (i, v.id_err.motor_lag * 100.0),
            ]
        })
        .collect();
    let col = |k: usize| errs.iter().map(|e| e[k]).collect::<Vec<_>>();
    let (c0, c1, c2) = (col(0), col(1), col(2));
    let f5 = dir.join("fleet_identification.png");
    plot::mixed(
        &f5,
        "Identification errors over the fleet",
        "vehicle",
        "error [%]",
        &[
            (
                Series {
                    label: "PWM map (rotor speed, PWM 60-255)",
                    points: &c0,
                },
                Style::Points,
            ),
            (
                Series {
                    label: "κ",
                    points: &c1,
                },
                Style::Points,
            ),
            (
                Series {
                    label: "motor lag (up or down)",
                    points: &c2,
                },
                Style::Points,
            ),
        ],
    )?;

    let mut s = Section::new(
        "fleet",
        "Fleet — every vehicle of the family, identified and flown",
    );
    s.row(
        "runs that held",
        "—",
        format!(
            "{held}/{total} ({:.1} %)",
            100.0 * held as f64 / total.max(1) as f64
        ),
        &format!(
            "{} vehicles × {} seeds × {run_s:.0} s: hovered to the end or landed on low battery; \
             {contact} with wall contact or a crash",
            fl.len(),
            seeds.len()
        ),
    );
    s.row(
        "largest distance from the start",
        "—",
        format!(
            "median {:.2} m, p95 {:.2} m, max {:.2} m",
            quantile(&dists, 0.5),
            quantile(&dists, 0.95),
            quantile(&dists, 1.0)
        ),
        "per run, during the hover",
    );
    s.row(
        "take-off drift",
        "—",
        format!(
            "median {:.3} m, p95 {:.3} m, max {:.3} m",
            quantile(&drifts, 0.5),
            quantile(&drifts, 0.95),
            quantile(&drifts, 1.0)
        ),
        "lift-off to the commanded height: largest horizontal distance from the lift-off point",
    );
    s.row(
        "identification errors (worst vehicle)",
        "—",
        format!(
            "PWM map {:.2} %, κ {:.2} %, motor lag {:.2} %",
            e_pwm * 100.0,
            e_k * 100.0,
            e_tau * 100.0
        ),
        "against the identified unit's own κ and lag (its spread included)",
    );
    let rng = |f: fn(&Member) -> f64, scale: f64, unit: &str| {
        let (lo, hi) = held_range(fl, f);
        format!("{:.1}–{:.1} {unit}", lo * scale, hi * scale)
    };
    s.row(
        "envelope held (every seed)",
        "—",
        format!(
            "mass {}, arm {}, motor lag {}, κ {}",
            rng(|m| m.mass, 1e3, "g"),
            rng(|m| m.arm_length, 1e3, "mm"),
            rng(|m| m.tau_up.max(m.tau_down), 1e3, "ms"),
            rng(|m| m.kappa, 1e8, "e-8")
        ),
        "the ranges of the vehicles every run of which held",
    );
    let failed: Vec<String> = fl
        .iter()
        .filter(|v| !v.runs.iter().all(Run::held))
        .map(|v| {
            let m = &v.member;
            format!(
                "`family:{}` ({:.1} g, {:.1} mm, τ {:.0}/{:.0} ms, κ {:.2e}, k {:.3} m: {})",
                m.index,
                m.mass * 1e3,
                m.arm_length * 1e3,
                m.tau_up * 1e3,
                m.tau_down * 1e3,
                m.kappa,
                m.yaw_torque_ratio,
                v.runs
                    .iter()
                    .filter(|r| !r.held())
                    .map(|r| format!("seed {} {} after {:.0} s", r.seed, r.end, r.hover_s))
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        })
        .collect();
    s.text =
        format!(
        "Vehicles 0–{} of the Crazyflie-class family (`plant/src/family.rs`: mass 27–45 g, arm \
         30–46 mm, inertia from m·l², κ 1.6–5.5e-8, a PWM map for a thrust-to-weight ratio of \
         1.9–2.6, motor lag 20–140 ms up and 0.75–2 times that down, yaw ratio 0.006–0.034 m, \
         up to 20 % thrust lost at full throttle; each in `indoor`'s room, sensors, spreads and \
         faults with a draft of 0–0.25 m/s, turbulence σ 0.05–0.2 m/s and 0.5–2 gusts a minute). \
         Each vehicle's config started from the shipped one with only the mass, the arm length \
         and the inertia estimated from both; `identify` (the full motor-stand sweep, pendulum and \
         motor steps, on unit {ID_SEED}) wrote the rest; the gains are the shipped gains.toml. \
         Then the hover mission ({run_s:.0} s) on units {:?}, in the in-process harness on {} \
         threads; the whole run took {wall:.0} s of wall time. {}\n",
        fl.len().saturating_sub(1),
        seeds,
        crate::workers(),
        if failed.is_empty() {
            "Every run held.".to_string()
        } else {
            format!("The vehicles that did not hold every run: {}.", failed.join("; "))
        }
    );
    s.figures = [f1, f2, f3, f4, f5]
        .iter()
        .map(|f| f.strip_prefix(&ctx.out_dir).unwrap_or(f).to_path_buf())
        .collect();
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_are_nearest_rank() {
        let x: Vec<f64> = (1..=100).map(|i| i as f64).collect();
        assert_eq!(quantile(&x, 0.5), 50.0);
        assert_eq!(quantile(&x, 0.95), 95.0);
        assert_eq!(quantile(&x, 1.0), 100.0);
        assert!(quantile(&[], 0.5).is_nan());
    }

    #[test]
    fn the_measured_config_holds_only_the_scale_and_the_ruler() {
        let base =
            std::fs::read_to_string(StackConfig::default_dir().join("vehicle.toml")).unwrap();
        let m = Member::draw(3);
        let text = measured_vehicle(&base, &m).unwrap();
        let v: quad_config::Vehicle = quad_config::parse_toml(&text, "t").unwrap();
        let shipped: quad_config::Vehicle = quad_config::parse_toml(&base, "t").unwrap();
        assert!((v.mass - m.mass).abs() < 1e-5 && (v.arm_length - m.arm_length).abs() < 1e-5);
        // the actuator stays the shipped one until identify writes it
        assert_eq!(v.kappa, shipped.kappa);
        assert_eq!(v.motor_tau_up, shipped.motor_tau_up);
        assert_eq!(v.yaw_torque_ratio, shipped.yaw_torque_ratio);
    }
}
