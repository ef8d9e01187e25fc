//! Phase 3 — attitude estimation with the stack's own sensors frontend and estimator.
//!
//! 1. Gyro-only drift: five stationary runs (motors off, on the floor), the bias calibrated from
//!    the still window as the stack does, then pure integration; drift in °/min.
//! 2. Complementary filter on a rotation rig: the pendulum rig swung by the motors through
//!    scripted tilts (a 30° rotation and back, then a slow swing), motors on (vibration). The
//!    estimate is compared with the plant's true roll: RMS error and jitter, for ρ = 0.005, 0.05,
//!    0.01 (the write-up's three values).
//! 3. The write-up's by-hand binary search for ρ, automated: a golden-section search on log ρ
//!    minimising the RMS error (same recordings for every ρ: the rig is open loop, so the
//!    objective is deterministic).

use crate::plot::{self, Series, Style};
use crate::report::Section;
use crate::{rms, sig, Ctx};
use anyhow::Result;
use ipc_types::{cal_state, ImuCal, TICK_S};
use plant::{Plant, PlantOptions, Profile, Rig};
use quad_config::{AttitudeMode, StackConfig};

fn with_estimator(cfg: &StackConfig, mode: AttitudeMode, rho: f64) -> StackConfig {
    let mut c = cfg.clone();
    c.gains.attitude_estimator.mode = mode;
    c.gains.attitude_estimator.rho = rho;
    c
}

/// One gyro-only stationary run: (time since calibration, pitch deg) and the drift in °/min.
pub fn gyro_only_run(
    profile: &Profile,
    cfg: &StackConfig,
    seed: u64,
    secs: f64,
) -> (Vec<(f64, f64)>, f64) {
    let cfg = with_estimator(cfg, AttitudeMode::GyroOnly, 0.0);
    let mut plant = Plant::new(
        profile.clone(),
        PlantOptions {
            seed,
            noise: true,
            rig: Rig::Free,
        },
    );
    let mut fe = sensors::Frontend::new(&cfg);
    let mut est = attitude::Estimator::new(&cfg);
    let mut pts = Vec::new();
    let mut t0 = None;
    let mut p0 = 0.0;
    let max_ticks = ((secs + 10.0) / TICK_S) as usize;
    for k in 0..max_ticks {
        let f = *plant.step(&[0.0; 4]);
        let imu = fe.step(&f.imu);
        let a = est.step(&imu);
        if imu.cal_state != cal_state::VALID {
            continue;
        }
        let t = k as f64 * TICK_S;
        let start = *t0.get_or_insert(t);
        if pts.is_empty() {
            p0 = a.euler[1];
        }
        pts.push((t - start, (a.euler[1] - p0).to_degrees()));
        if t - start >= secs {
            break;
        }
    }
    let drift = pts.last().map(|p| p.1 / p.0 * 60.0).unwrap_or(f64::NAN);
    (pts, drift)
}

/// A recording of the rotation rig: calibrated IMU samples and the true roll, per tick.
pub struct RigRecording {
    pub imu: Vec<ImuCal>,
    pub truth_roll: Vec<f64>,
    /// First tick that counts for the error (calibrated and spun up).
    pub eval_from: usize,
}

/// Rotor speed that holds the pendulum at tilt β (from the stack's vehicle.toml).
fn omega_for_tilt(cfg: &StackConfig, beta_deg: f64) -> f64 {
    let v = &cfg.vehicle;
    (v.mass * v.gravity * beta_deg.to_radians().sin() / (4.0 * v.kappa)).sqrt()
}

/// The scripted tilt of the rig at time t (s): still (calibration), 20°, 50° (a 30° rotation),
/// back to 20°, then a slow swing 35 ± 15°.
pub fn tilt_script(t: f64) -> Option<f64> {
    match t {
        t if t < 1.5 => None,
        t if t < 4.0 => Some(20.0),
        t if t < 7.0 => Some(50.0),
        t if t < 10.0 => Some(20.0),
        t => Some(35.0 + 15.0 * (std::f64::consts::TAU * 0.4 * (t - 10.0)).sin()),
    }
}

pub fn record_rig(profile: &Profile, cfg: &StackConfig, seed: u64, secs: f64) -> RigRecording {
    let mut plant = Plant::new(
        profile.clone(),
        PlantOptions {
            seed,
            noise: true,
            rig: Rig::Pendulum,
        },
    );
    let mut fe = sensors::Frontend::new(cfg);
    let (v, n) = (&cfg.vehicle, (secs / TICK_S) as usize);
    let mut rec = RigRecording {
        imu: Vec::with_capacity(n),
        truth_roll: Vec::with_capacity(n),
        eval_from: (2.5 / TICK_S) as usize,
    };
    for k in 0..n {
        let f = *plant.frame();
        rec.imu.push(fe.step(&f.imu));
        rec.truth_roll.push(f.truth.euler[0]);
        let pwm = match tilt_script(k as f64 * TICK_S) {
            None => 0.0,
            Some(b) => v.pwm_offset + v.pwm_slope * omega_for_tilt(cfg, b),
        };
        plant.step(&[pwm; 4]);
    }
    rec
}

/// Filter result on a recording.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct FilterScore {
    pub rho: f64,
    /// RMS of estimated − true roll, deg.
    pub rms_deg: f64,
    /// Jitter: RMS of the error minus its 50 ms moving average, deg.
    pub jitter_deg: f64,
    /// Largest |error|, deg.
    pub max_deg: f64,
}

/// Runs the stack's estimator with ρ over a recording; `uncalibrated` adds the calibrated bias
/// back (the filter then sees the raw turn-on bias). Returns the score and the roll estimate.
pub fn score(
    cfg: &StackConfig,
    rec: &RigRecording,
    rho: f64,
    uncalibrated: bool,
) -> (FilterScore, Vec<f64>) {
    let mode = if rho > 0.0 {
        AttitudeMode::Complementary
    } else {
        AttitudeMode::GyroOnly
    };
    let mut est = attitude::Estimator::new(&with_estimator(cfg, mode, rho));
    let mut roll = Vec::with_capacity(rec.imu.len());
    for s in &rec.imu {
        let mut s = *s;
        if uncalibrated {
            for i in 0..3 {
                s.gyro[i] += s.gyro_bias[i];
            }
        }
        roll.push(est.step(&s).euler[0]);
    }
    let err: Vec<f64> = (rec.eval_from..roll.len())
        .map(|k| {
            let d = roll[k] - rec.truth_roll[k];
            (d + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
        })
        .map(f64::to_degrees)
        .collect();
    let w = 25usize;
    let hp: Vec<f64> = (0..err.len())
        .map(|k| {
            let (a, b) = (k.saturating_sub(w / 2), (k + w / 2 + 1).min(err.len()));
            err[k] - err[a..b].iter().sum::<f64>() / (b - a) as f64
        })
        .collect();
    let sc = FilterScore {
        rho,
        rms_deg: rms(&err),
        jitter_deg: rms(&hp),
        max_deg: err.iter().fold(0.0f64, |m, e| m.max(e.abs())),
    };
    (sc, roll)
}

/// Mean RMS error over several recordings.
pub fn objective(cfg: &StackConfig, recs: &[RigRecording], rho: f64, uncalibrated: bool) -> f64 {
    recs.iter()
        .map(|r| score(cfg, r, rho, uncalibrated).0.rms_deg)
        .sum::<f64>()
        / recs.len() as f64
}

/// Golden-section search for the minimum of `f` over log10 ρ in [lo, hi] (ρ values); returns the
/// best ρ and every evaluation (ρ, f).
pub fn search_rho(
    mut f: impl FnMut(f64) -> f64,
    lo: f64,
    hi: f64,
    tol_decades: f64,
) -> (f64, Vec<(f64, f64)>) {
    let g = (5f64.sqrt() - 1.0) / 2.0;
    let (mut a, mut b) = (lo.log10(), hi.log10());
    let mut evals = Vec::new();
    let mut eval = |x: f64, ev: &mut Vec<(f64, f64)>| {
        let r = 10f64.powf(x);
        let v = f(r);
        ev.push((r, v));
        v
    };
    let mut c = b - g * (b - a);
    let mut d = a + g * (b - a);
    let mut fc = eval(c, &mut evals);
    let mut fd = eval(d, &mut evals);
    while b - a > tol_decades {
        if fc < fd {
            b = d;
            d = c;
            fd = fc;
            c = b - g * (b - a);
            fc = eval(c, &mut evals);
        } else {
            a = c;
            c = d;
            fc = fd;
            d = a + g * (b - a);
            fd = eval(d, &mut evals);
        }
    }
    let best = evals.iter().cloned().fold(
        (f64::NAN, f64::INFINITY),
        |m, e| if e.1 < m.1 { e } else { m },
    );
    (best.0, evals)
}

pub fn run(ctx: &Ctx) -> Result<Section> {
    let profile = crate::world(ctx)?;
    let cfg = crate::stack_config(ctx)?;
    let out = &ctx.out_dir;

    // 1. gyro-only drift
    let secs = if ctx.quick { 10.0 } else { 30.0 };
    let runs: Vec<(Vec<(f64, f64)>, f64)> = (0..5)
        .map(|i| gyro_only_run(&profile, &cfg, ctx.seed + i, secs))
        .collect();
    let drifts: Vec<f64> = runs.iter().map(|r| r.1).collect();
    let mean_abs = drifts.iter().map(|d| d.abs()).sum::<f64>() / drifts.len() as f64;
    let labels: Vec<String> = (1..=5).map(|i| format!("run {i}")).collect();
    let series: Vec<Series> = runs
        .iter()
        .zip(&labels)
        .map(|(r, l)| Series {
            label: l,
            points: &r.0,
        })
        .collect();
    plot::lines(
        &out.join("attitude_gyro_drift.png"),
        &format!("Gyro-only pitch, five stationary {secs:.0} s runs (bias calibrated)"),
        "time since calibration [s]",
        "pitch [deg]",
        &series,
    )?;

    // 2. complementary filter on the rig
    let rig_s = 16.0;
    let n_rec = if ctx.quick { 2 } else { 4 };
    let recs: Vec<RigRecording> = (0..n_rec)
        .map(|i| record_rig(&profile, &cfg, ctx.seed + 20 + i, rig_s))
        .collect();
    let rhos = [0.005, 0.05, 0.01];
    let scores: Vec<(FilterScore, Vec<f64>)> = rhos
        .iter()
        .map(|r| score(&cfg, &recs[0], *r, false))
        .collect();
    let gyro_only = score(&cfg, &recs[0], 0.0, false).0;
    let t_of = |k: usize| k as f64 * TICK_S;
    let truth_pts: Vec<(f64, f64)> = recs[0]
        .truth_roll
        .iter()
        .enumerate()
        .map(|(k, r)| (t_of(k), 90.0 - r.to_degrees()))
        .collect();
    let est_pts: Vec<Vec<(f64, f64)>> = scores
        .iter()
        .map(|s| {
            s.1.iter()
                .enumerate()
                .map(|(k, r)| (t_of(k), 90.0 - r.to_degrees()))
                .collect()
        })
        .collect();
    let l: Vec<String> = rhos.iter().map(|r| format!("ρ = {r}")).collect();
    plot::lines(
        &out.join("attitude_rho.png"),
        "Complementary filter on the rotation rig (motors on)",
        "time [s]",
        "tilt from hanging [deg]",
        &[
            Series {
                label: &l[0],
                points: &est_pts[0],
            },
            Series {
                label: &l[1],
                points: &est_pts[1],
            },
            Series {
                label: &l[2],
                points: &est_pts[2],
            },
            Series {
                label: "truth",
                points: &truth_pts,
            },
        ],
    )?;
    let err_pts: Vec<Vec<(f64, f64)>> = scores
        .iter()
        .map(|s| {
            s.1.iter()
                .enumerate()
                .skip(recs[0].eval_from)
                .map(|(k, r)| (t_of(k), (r - recs[0].truth_roll[k]).to_degrees()))
                .collect()
        })
        .collect();
    plot::lines(
        &out.join("attitude_rho_error.png"),
        "Estimate − truth on the rig",
        "time [s]",
        "roll error [deg]",
        &[
            Series {
                label: &l[0],
                points: &err_pts[0],
            },
            Series {
                label: &l[1],
                points: &err_pts[1],
            },
            Series {
                label: &l[2],
                points: &err_pts[2],
            },
        ],
    )?;

    // 3. the search, calibrated (the stack) and with the raw turn-on bias (as a filter without
    // the stack's bias calibration would see it)
    let (lo, hi, tol) = (3e-4, 0.3, 0.01);
    let (best, evals) = search_rho(|r| objective(&cfg, &recs, r, false), lo, hi, tol);
    let (best_u, evals_u) = search_rho(|r| objective(&cfg, &recs, r, true), lo, hi, tol);
    let curve = |unc: bool| -> Vec<(f64, f64)> {
        (0..=60)
            .map(|i| 10f64.powf(lo.log10() + (hi / lo).log10() * i as f64 / 60.0))
            .map(|r| (r.log10(), objective(&cfg, &recs, r, unc)))
            .collect()
    };
    let (c_cal, c_unc) = (curve(false), curve(true));
    let e_cal: Vec<(f64, f64)> = evals.iter().map(|e| (e.0.log10(), e.1)).collect();
    let e_unc: Vec<(f64, f64)> = evals_u.iter().map(|e| (e.0.log10(), e.1)).collect();
    plot::mixed(
        &out.join("attitude_rho_search.png"),
        "RMS roll error vs ρ, with the golden-section search's evaluations",
        "log10 ρ",
        "RMS error [deg]",
        &[
            (
                Series {
                    label: "bias calibrated (stack)",
                    points: &c_cal,
                },
                Style::Lines,
            ),
            (
                Series {
                    label: "raw turn-on bias",
                    points: &c_unc,
                },
                Style::Lines,
            ),
            (
                Series {
                    label: "search, calibrated",
                    points: &e_cal,
                },
                Style::Points,
            ),
            (
                Series {
                    label: "search, raw bias",
                    points: &e_unc,
                },
                Style::Points,
            ),
        ],
    )?;
    let best_score = score(&cfg, &recs[0], best, false).0;

    let mut s = Section::new("attitude", "Phase 3 — attitude estimation");
    s.row(
        "gyro-only drift, 5 stationary runs [°/min]",
        "≈ 0.2 (1° per 5 min)",
        format!(
            "mean |drift| {} (runs: {})",
            sig(mean_abs, 2),
            drifts
                .iter()
                .map(|d| sig(*d, 2))
                .collect::<Vec<_>>()
                .join(", ")
        ),
        &format!(
            "{secs:.0} s each after the stack's 1 s still-window bias calibration: what is left is \
             the calibration's residual (noise over the 1 s window) and the bias's slow walk"
        ),
    );
    s.row(
        "gyro-only on the rig: RMS error [deg]",
        "—",
        sig(gyro_only.rms_deg, 3),
        "ρ = 0: bias residual and vibration integrate",
    );
    let verdict = ["too low: drifts", "too high: follows noise", "chosen"];
    for ((sc, _), v) in scores.iter().zip(verdict) {
        s.row(
            &format!("ρ = {}: RMS error / jitter / max [deg]", sc.rho),
            v,
            format!(
                "{} / {} / {}",
                sig(sc.rms_deg, 3),
                sig(sc.jitter_deg, 2),
                sig(sc.max_deg, 3)
            ),
            "rotation rig, motors on",
        );
    }
    s.row(
        "ρ from the search (bias calibrated)",
        "0.01 (by hand)",
        format!(
            "{} (RMS {} deg, {} evaluations)",
            sig(best, 3),
            sig(best_score.rms_deg, 3),
            evals.len()
        ),
        "golden section on log ρ, mean of the recordings",
    );
    s.row(
        "ρ from the search (raw turn-on bias)",
        "0.01 (by hand)",
        format!(
            "{} (RMS {} deg)",
            sig(best_u, 3),
            sig(objective(&cfg, &recs, best_u, true), 3)
        ),
        "without the stack's bias calibration the optimum moves up",
    );
    s.text = format!(
        "Drift: five {secs:.0} s runs resting with motors off, the stack's sensors frontend \
         (bias from a 1 s still window) and its estimator in gyro-only mode. Filter: the pendulum \
         rig, hinged about body x, swung by the motors (commanded through the stack's \
         vehicle.toml) through 20° → 50° → 20° (a 30° rotation and back) and a 0.4 Hz ±15° \
         swing, with motor vibration on every sensor; {n_rec} recordings of {rig_s} s, error \
         = estimated − true roll from 2.5 s on. The search minimises the mean RMS error over \
         the recordings on log ρ ∈ [{lo}, {hi}].\n"
    );
    s.figures = [
        "attitude_gyro_drift.png",
        "attitude_rho.png",
        "attitude_rho_error.png",
        "attitude_rho_search.png",
    ]
    .iter()
    .map(|f| f.into())
    .collect();
    Ok(s)
}
