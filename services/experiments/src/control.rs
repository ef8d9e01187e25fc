//! Phase 4 — attitude control: the 30° pitch step (0→90 % rise, overshoot, settling on plant
//! truth) with the write-up's gains and ours, the write-up's reduced-vertical-acceleration
//! variant, a purposely unstable (inverted) rate gain with the measured doubling time beside the
//! linearized loop's, and τ_rate = 0.025 s.
//!
//! The steps fly in a hall (the profile's room enlarged to 40 × 40 × 10 m, nothing else changed):
//! 30° of tilt accelerates the vehicle at 5.7 m/s², which would reach a wall of the 3 m room in
//! 0.7 s. Hand-overs to other gains use the supervisor's resume path (a fresh controller from the
//! last setpoint).

use crate::flight::{End, Flight, Swap};
use crate::report::{Row, Section};
use crate::stepmetrics::{dominant_root, doubling_time, step_metrics, StepMetrics};
use crate::{plot, Ctx};
use anyhow::Result;
use plant::{PlantOptions, Profile, Rig};
use quad_config::StackConfig;

/// Hover time before the step, s.
pub const STEP_AT_S: f64 = 3.0;
/// How long the step is held, s.
pub const STEP_HOLD_S: f64 = 1.5;
/// Settling band, fraction of the step.
pub const BAND: f64 = 0.05;

/// One recorded tick of a step flight (time from the step, angles in degrees).
#[derive(Debug, Clone, Copy, Default)]
pub struct Rec {
    pub t: f64,
    pub pitch_true: f64,
    pub pitch_est: f64,
    pub pitch_des: f64,
    /// True pitch rate, rad/s.
    pub rate_true: f64,
    /// True rotor thrusts, N.
    pub thrust: [f64; 4],
    pub height: f64,
}

/// The truth profile in a hall.
pub fn hall(profile: &Profile) -> Profile {
    let mut p = profile.clone();
    p.room.size = [40.0, 40.0, 10.0];
    p
}

/// The stack's config for a step flight: hover at 1 m, then `pitch_deg` at [`STEP_AT_S`]; the
/// attitude estimator integrates the gyro only (see the module text: with the complementary
/// filter a held tilt runs away, which is the estimator's limit, not the loop's).
pub fn step_config(base: &StackConfig, pitch_deg: f64) -> Result<StackConfig> {
    step_config_with(base, pitch_deg, "gyro_only")
}

/// As [`step_config`] with the attitude estimator `mode` (`gyro_only` or `complementary`).
pub fn step_config_with(base: &StackConfig, pitch_deg: f64, mode: &str) -> Result<StackConfig> {
    base.with_overrides(&[
        format!("attitude_estimator.mode=\"{mode}\""),
        // as in the write-up's framework: the motors on their own lag (no compensation in the
        // mixer) and its 1 s velocity damping around the attitude loop these numbers are about
        "mixer.lag_target_s=0.0".into(),
        "hover.tau_velocity=1.0".into(),
        "mission.takeoff_height=1.0".into(),
        format!("mission.hover_s={}", STEP_AT_S + STEP_HOLD_S + 3.0),
        format!("mission.attitude_steps=[[{STEP_AT_S}, 0.0, {pitch_deg}]]"),
        format!("mission.step_hold_s={STEP_HOLD_S}"),
    ])
}

/// With other attitude gains (tilt axes `rate`, `angle`; yaw kept).
pub fn with_gains(cfg: &StackConfig, rate: f64, angle: f64) -> StackConfig {
    let mut c = cfg.clone();
    c.gains.attitude_control.tau_rate[0] = rate;
    c.gains.attitude_control.tau_rate[1] = rate;
    c.gains.attitude_control.tau_angle[0] = angle;
    c.gains.attitude_control.tau_angle[1] = angle;
    c
}

/// Flies `cfg` (with hand-overs) in the hall; records from 0.5 s before the step.
pub fn fly_step(
    profile: &Profile,
    cfg: &StackConfig,
    swaps: Vec<Swap>,
    seed: u64,
    max_after_s: f64,
) -> (Vec<Rec>, End) {
    let mut f = Flight::new(
        hall(profile),
        PlantOptions {
            seed,
            noise: true,
            rig: Rig::Free,
        },
        cfg.clone(),
        60.0,
    );
    f.swaps = swaps;
    let mut recs = Vec::new();
    let mut stop = false;
    let (end, _) = f.fly(|k| {
        let t = k.t_hover - STEP_AT_S;
        if k.t_hover < 0.0 || t < -0.5 || stop {
            return;
        }
        if t > max_after_s {
            stop = true;
            return;
        }
        let tr = &k.frame.truth;
        recs.push(Rec {
            t,
            pitch_true: tr.euler[1].to_degrees(),
            pitch_est: k.out.attitude.euler[1].to_degrees(),
            pitch_des: k.out.control.attitude_cmd.euler[1].to_degrees(),
            rate_true: tr.body_rates[1],
            thrust: tr.rotor_thrust,
            height: tr.position[2],
        });
    });
    (recs, end)
}

/// Step metrics of the true pitch over the hold, for a step to `target_deg`.
pub fn metrics(recs: &[Rec], target_deg: f64) -> StepMetrics {
    let pts: Vec<(f64, f64)> = recs
        .iter()
        .filter(|r| r.t <= STEP_HOLD_S)
        .map(|r| (r.t, r.pitch_true))
        .collect();
    let y0 = recs
        .iter()
        .filter(|r| r.t < 0.0)
        .map(|r| r.pitch_true)
        .sum::<f64>()
        / recs.iter().filter(|r| r.t < 0.0).count().max(1) as f64;
    step_metrics(&pts, 0.0, y0, target_deg, BAND)
}

/// Peak |pitch − its mean| in consecutive windows after `from` s (an oscillation's envelope).
pub fn envelope(recs: &[Rec], from: f64, window: f64, n: usize) -> Vec<f64> {
    (0..n)
        .map(|i| {
            let a = from + i as f64 * window;
            let w: Vec<f64> = recs
                .iter()
                .filter(|r| r.t >= a && r.t < a + window)
                .map(|r| r.pitch_true)
                .collect();
            if w.is_empty() {
                return f64::NAN;
            }
            let m = w.iter().sum::<f64>() / w.len() as f64;
            w.iter().map(|x| (x - m).abs()).fold(0.0, f64::max)
        })
        .collect()
}

/// The course framework's handout attitude gains (τ_rate, τ_angle), on which the write-up's
/// phase-4 experiments ran (../shared/reference/writeup-framework.md).
pub const HANDOUT: (f64, f64) = (0.04, 0.4);
/// How long the step with the handout's gains is held, s.
pub const HANDOUT_HOLD_S: f64 = 3.0;

/// "reproduced (within ±p %)" or "not reproduced (x % off)" for a measurement against the
/// write-up's number.
fn within(x: f64, target: f64, tol: f64) -> String {
    let off = x / target - 1.0;
    if off.abs() <= tol {
        format!(
            "reproduced (within ±{:.0} %: {:+.0} %)",
            tol * 100.0,
            off * 100.0
        )
    } else {
        format!(
            "not reproduced ({:+.0} % off, ±{:.0} % asked)",
            off * 100.0,
            tol * 100.0
        )
    }
}

/// Step metrics over the first `hold` s after the step.
pub fn metrics_over(recs: &[Rec], target_deg: f64, hold: f64) -> StepMetrics {
    let pts: Vec<(f64, f64)> = recs
        .iter()
        .filter(|r| r.t <= hold)
        .map(|r| (r.t, r.pitch_true))
        .collect();
    let pre: Vec<f64> = recs
        .iter()
        .filter(|r| r.t < 0.0)
        .map(|r| r.pitch_true)
        .collect();
    let y0 = pre.iter().sum::<f64>() / pre.len().max(1) as f64;
    step_metrics(&pts, 0.0, y0, target_deg, BAND)
}

/// Mean step metrics over seeds for a step held `hold` s (rise, overshoot, settling; worst
/// overshoot).
fn seeds_metrics_over(
    profile: &Profile,
    cfg: &StackConfig,
    seeds: &[u64],
    hold: f64,
) -> (f64, f64, f64, f64) {
    let mut r = (0.0, 0.0, 0.0, 0.0f64);
    for &s in seeds {
        let (recs, _) = fly_step(profile, cfg, vec![], s, hold);
        let m = metrics_over(&recs, 30.0, hold);
        r.0 += m.rise_s.unwrap_or(f64::INFINITY);
        r.1 += m.overshoot_pct;
        r.2 += m.settling_s.unwrap_or(f64::INFINITY);
        r.3 = r.3.max(m.overshoot_pct);
    }
    let n = seeds.len() as f64;
    (r.0 / n, r.1 / n, r.2 / n, r.3)
}

/// Loop delay assumed by the linearized predictions: half a tick of IMU averaging plus half a
/// tick of command hold, s.
pub const LOOP_DELAY_S: f64 = ipc_types::TICK_S;

/// Mean step metrics of `cfg` over seeds (rise, overshoot, settling; worst overshoot).
fn seeds_metrics(profile: &Profile, cfg: &StackConfig, seeds: &[u64]) -> (f64, f64, f64, f64) {
    let mut r = (0.0, 0.0, 0.0, 0.0f64);
    for &s in seeds {
        let (recs, _) = fly_step(profile, cfg, vec![], s, STEP_HOLD_S);
        let m = metrics(&recs, 30.0);
        r.0 += m.rise_s.unwrap_or(f64::INFINITY);
        r.1 += m.overshoot_pct;
        r.2 += m.settling_s.unwrap_or(f64::INFINITY);
        r.3 = r.3.max(m.overshoot_pct);
    }
    let n = seeds.len() as f64;
    (r.0 / n, r.1 / n, r.2 / n, r.3)
}

/// The outcome of [`tune`].
#[derive(Debug, Clone, Copy)]
pub struct Tuned {
    pub tau_rate: f64,
    pub tau_angle: f64,
    /// Mean rise, mean overshoot, mean settling, worst overshoot over the seeds.
    pub metrics: (f64, f64, f64, f64),
    /// Whether a grid point met the goal (worst overshoot ≤ 3 %, settles); if none did, the one
    /// with the smallest worst overshoot.
    pub met: bool,
}

/// Grid search of the tilt-axis gains: the fastest mean rise whose worst overshoot over the
/// seeds stays below 3 % and which settles; when no grid point does, the one with the smallest
/// worst overshoot (the grid is in the configured time constants, which the controller scales
/// by the vehicle's motor lag).
pub fn tune(profile: &Profile, base: &StackConfig, seeds: &[u64]) -> Tuned {
    let mut best: Option<Tuned> = None;
    let mut least: Option<Tuned> = None;
    for tr in [0.015, 0.02, 0.025, 0.03, 0.035] {
        for ta in [0.07, 0.08, 0.09, 0.097, 0.11] {
            let m = seeds_metrics(profile, &with_gains(base, tr, ta), seeds);
            let t = Tuned {
                tau_rate: tr,
                tau_angle: ta,
                metrics: m,
                met: true,
            };
            if m.3 <= 3.0 && m.2.is_finite() && best.map(|b| m.0 < b.metrics.0).unwrap_or(true) {
                best = Some(t);
            }
            if m.3.is_finite() && least.map(|b| m.3 < b.metrics.3).unwrap_or(true) {
                least = Some(Tuned { met: false, ..t });
            }
        }
    }
    best.or(least).expect("the grid has points")
}

fn ms(x: Option<f64>) -> String {
    x.map(|v| format!("{:.0} ms", v * 1e3))
        .unwrap_or_else(|| "—".into())
}

fn series(recs: &[Rec], f: impl Fn(&Rec) -> f64) -> Vec<(f64, f64)> {
    recs.iter().map(|r| (r.t, f(r))).collect()
}

pub fn run(ctx: &Ctx) -> Result<Section> {
    let profile = flightctl::load_profile(&ctx.vehicle)?;
    let base = crate::stack_config(ctx)?;
    let tau_m = profile.motor.tau_up;
    let seeds: Vec<u64> = if ctx.quick {
        vec![ctx.seed]
    } else {
        (ctx.seed..ctx.seed + 3).collect()
    };
    let dir = ctx.out_dir.join("control");
    std::fs::create_dir_all(&dir)?;
    let mut rows = Vec::new();
    let mut text = String::new();
    let mut figures = Vec::new();
    // the write-up's final values (phase 6) and the framework's handout values its phase-4
    // experiments ran on (the attitude lab: τ_rate 0.04 s, τ_angle 0.4 s)
    let wu = (0.035, 0.097);
    let ho = HANDOUT;

    // ---- 30° step: the handout's gains (the write-up's step), the final gains, the
    // complementary filter's runaway, our tuning
    let step = step_config(&base, 30.0)?;
    // the handout's angle loop is 4× slower: the step is held 3 s
    let hold = HANDOUT_HOLD_S;
    let hcfg = with_gains(
        &step.with_overrides(&[format!("mission.step_hold_s={hold}")])?,
        ho.0,
        ho.1,
    );
    let (hrecs, _) = fly_step(&profile, &hcfg, vec![], ctx.seed, hold);
    let hm = metrics_over(&hrecs, 30.0, hold);
    let hmean = seeds_metrics_over(&profile, &hcfg, &seeds, hold);
    let wcfg = with_gains(&step, wu.0, wu.1);
    let (wrecs, _) = fly_step(&profile, &wcfg, vec![], ctx.seed, STEP_HOLD_S + 1.0);
    let wm = metrics(&wrecs, 30.0);
    let wmean = seeds_metrics(&profile, &wcfg, &seeds);
    let tuned = tune(&profile, &step, &seeds);
    let (ctr, cta, cm) = (tuned.tau_rate, tuned.tau_angle, tuned.metrics);
    let tcfg = with_gains(&step, ctr, cta);
    let (trecs, _) = fly_step(&profile, &tcfg, vec![], ctx.seed, STEP_HOLD_S + 1.0);
    let tm = metrics(&trecs, 30.0);
    let comp = with_gains(&step_config_with(&base, 30.0, "complementary")?, wu.0, wu.1);
    let (crecs, cend) = fly_step(&profile, &comp, vec![], ctx.seed, STEP_HOLD_S + 1.0);
    let cmx = metrics(&crecs, 30.0);
    let runaway = crecs
        .iter()
        .find(|r| r.t > 0.0 && r.pitch_true > 45.0)
        .map(|r| r.t);
    println!(
        "phase 4 — 30° pitch step (plant truth, {} seeds, hall)",
        seeds.len()
    );
    println!("  gains (τ_rate, τ_angle)        rise     overshoot  settling(±5 %)");
    println!(
        "  handout  ({:.3}, {:.3})       {:>7}   {:>6.1} %   {:>7}   (mean over seeds: rise {:.0} ms, overshoot {:.1} %, worst {:.1} %)",
        ho.0, ho.1, ms(hm.rise_s), hm.overshoot_pct, ms(hm.settling_s), hmean.0 * 1e3, hmean.1, hmean.3
    );
    println!(
        "  write-up (0.035, 0.097)      {:>7}   {:>6.1} %   {:>7}   (mean over seeds: rise {:.0} ms, overshoot {:.1} %, worst {:.1} %)",
        ms(wm.rise_s), wm.overshoot_pct, ms(wm.settling_s), wmean.0 * 1e3, wmean.1, wmean.3
    );
    println!(
        "  tuned    ({ctr:.3}, {cta:.3})      {:>7}   {:>6.1} %   {:>7}   (mean over seeds: rise {:.0} ms, overshoot {:.1} %, worst {:.1} %)",
        ms(tm.rise_s), tm.overshoot_pct, ms(tm.settling_s), cm.0 * 1e3, cm.1, cm.3
    );
    println!(
        "  write-up gains, complementary ρ=0.01: rise {}, true pitch passes 45° at {} ({:?})",
        ms(cmx.rise_s),
        ms(runaway),
        cend
    );
    rows.push(Row {
        quantity: format!(
            "30° pitch step, 0→90 % rise (handout gains τ_rate {}, τ_angle {})",
            ho.0, ho.1
        ),
        writeup: "1.03 s".into(),
        ours: format!("{} (overshoot {:.1} %)", ms(hm.rise_s), hm.overshoot_pct),
        comment: format!(
            "{}; truth; gyro-only estimate; mean of {} seeds {:.0} ms",
            within(hmean.0, 1.03, 0.2),
            seeds.len(),
            hmean.0 * 1e3
        ),
    });
    rows.push(Row {
        quantity: format!(
            "30° pitch step, 0→90 % rise (final gains τ_rate {}, τ_angle {})",
            wu.0, wu.1
        ),
        writeup: "— (its step flew the handout's)".into(),
        ours: format!("{} (overshoot {:.1} %)", ms(wm.rise_s), wm.overshoot_pct),
        comment: format!(
            "truth; gyro-only estimate; mean of {} seeds {:.0} ms",
            seeds.len(),
            wmean.0 * 1e3
        ),
    });
    rows.push(Row {
        quantity: "30° pitch step, tuned".into(),
        writeup: "—".into(),
        ours: format!(
            "rise {}, overshoot {:.1} %, settling {}",
            ms(tm.rise_s),
            tm.overshoot_pct,
            ms(tm.settling_s)
        ),
        comment: if tuned.met {
            format!(
                "τ_rate {ctr}, τ_angle {cta} (grid search, worst overshoot over seeds {:.1} %)",
                cm.3
            )
        } else {
            format!(
                "no grid point kept the worst overshoot ≤ 3 %; the lowest: τ_rate {ctr}, τ_angle {cta}, worst {:.1} %",
                cm.3
            )
        },
    });
    rows.push(Row {
        quantity: "held 30° with the complementary filter".into(),
        writeup: "—".into(),
        ours: format!("true pitch > 45° after {}", ms(runaway)),
        comment: format!(
            "accelerometer reads ≈ 0° in accelerated flight; estimate decays to it (τ = {:.1} s)",
            ipc_types::TICK_S / comp.gains.attitude_estimator.rho
        ),
    });
    let f1 = dir.join("step.png");
    plot::lines(
        &f1,
        "30° pitch step (plant truth)",
        "time from step, s",
        "pitch, deg",
        &[
            plot::Series {
                label: "desired",
                points: &series(&wrecs, |r| r.pitch_des),
            },
            plot::Series {
                label: "handout gains 0.04/0.4 (truth)",
                points: &series(&hrecs, |r| r.pitch_true),
            },
            plot::Series {
                label: "final gains 0.035/0.097 (truth)",
                points: &series(&wrecs, |r| r.pitch_true),
            },
            plot::Series {
                label: "tuned (truth)",
                points: &series(&trecs, |r| r.pitch_true),
            },
        ],
    )?;
    let f2 = dir.join("step_complementary.png");
    plot::lines(
        &f2,
        &format!(
            "30° step with the complementary filter (ρ = {})",
            comp.gains.attitude_estimator.rho
        ),
        "time from step, s",
        "pitch, deg",
        &[
            plot::Series {
                label: "desired",
                points: &series(&crecs, |r| r.pitch_des),
            },
            plot::Series {
                label: "truth",
                points: &series(&crecs, |r| r.pitch_true),
            },
            plot::Series {
                label: "estimate",
                points: &series(&crecs, |r| r.pitch_est),
            },
        ],
    )?;

    // ---- reduced vertical acceleration: at the step, collective for 8 m/s² (height loop off)
    let mut reduced = wcfg.with_overrides(&[
        "vehicle.gravity=8.0".into(),
        "hover.height_omega_n=1e-6".into(),
        "hover.height_ki=0.0".into(),
    ])?;
    reduced.gains.hover.height_zeta = 0.0;
    let swaps = vec![
        Swap {
            at_s: STEP_AT_S,
            config: reduced,
        },
        Swap {
            at_s: STEP_AT_S + STEP_HOLD_S,
            config: wcfg.clone(),
        },
    ];
    let (rrecs, _) = fly_step(&profile, &wcfg, swaps, ctx.seed, STEP_HOLD_S + 1.0);
    let rm = metrics(&rrecs, 30.0);
    let chatter = |recs: &[Rec]| {
        // RMS of the true pitch about a 50 ms moving mean over the hold after the rise
        let w: Vec<f64> = recs
            .iter()
            .filter(|r| r.t > 0.4 && r.t < STEP_HOLD_S)
            .map(|r| r.pitch_true)
            .collect();
        let k = 12usize;
        let mut s = 0.0;
        let mut n: f64 = 0.0;
        for i in k..w.len().saturating_sub(k) {
            let m = w[i - k..=i + k].iter().sum::<f64>() / (2 * k + 1) as f64;
            s += (w[i] - m).powi(2);
            n += 1.0;
        }
        (s / n.max(1.0)).sqrt()
    };
    let min_motor = |recs: &[Rec]| {
        recs.iter()
            .filter(|r| r.t >= 0.0 && r.t < 0.3)
            .flat_map(|r| r.thrust)
            .fold(f64::INFINITY, f64::min)
    };
    println!(
        "  reduced vertical acceleration 8 m/s²: rise {}, overshoot {:.1} %, settling {}, pitch jitter {:.3}° (nominal {:.3}°), smallest motor thrust {:.4} N (nominal {:.4} N)",
        ms(rm.rise_s), rm.overshoot_pct, ms(rm.settling_s), chatter(&rrecs), chatter(&wrecs), min_motor(&rrecs), min_motor(&wrecs)
    );
    rows.push(Row {
        quantity: "30° step, vertical acceleration 8 m/s²".into(),
        writeup: "rise 0.892 s, choppier".into(),
        ours: format!(
            "rise {}, overshoot {:.1} %, jitter {:.3}° vs {:.3}°",
            ms(rm.rise_s),
            rm.overshoot_pct,
            chatter(&rrecs),
            chatter(&wrecs)
        ),
        comment: "collective m·8/cos θ from the step on (height loop off), write-up gains".into(),
    });
    let f3 = dir.join("reduced_accel.png");
    let motors: Vec<Vec<(f64, f64)>> = (0..4).map(|i| series(&rrecs, |r| r.thrust[i])).collect();
    plot::lines(
        &f3,
        "Per-motor thrust, step with 8 m/s² collective",
        "time from step, s",
        "thrust, N",
        &[
            plot::Series {
                label: "motor 1",
                points: &motors[0],
            },
            plot::Series {
                label: "motor 2",
                points: &motors[1],
            },
            plot::Series {
                label: "motor 3",
                points: &motors[2],
            },
            plot::Series {
                label: "motor 4",
                points: &motors[3],
            },
        ],
    )?;

    // ---- purposely unstable: inverted pitch-rate gain from STEP_AT_S on
    let hover = step_config(&base, 0.0)?.with_overrides(&["mission.attitude_steps=[]".into()])?;
    let hover = with_gains(&hover, ho.0, ho.1);
    let mut unstable = hover.clone();
    unstable.gains.attitude_control.tau_rate[1] = -ho.0;
    let (urecs, _) = fly_step(
        &profile,
        &hover,
        vec![Swap {
            at_s: STEP_AT_S,
            config: unstable,
        }],
        ctx.seed,
        1.0,
    );
    let upts: Vec<(f64, f64)> = urecs
        .iter()
        .filter(|r| r.t >= 0.0)
        .map(|r| (r.t, r.rate_true))
        .collect();
    let dbl = doubling_time(&upts, 0.05, 5.0);
    let pred0 = dominant_root(tau_m, -ho.0, ho.1, 1e-9);
    let pred1 = dominant_root(tau_m, -ho.0, ho.1, LOOP_DELAY_S);
    let pred_nolag = dominant_root(1e-9, -ho.0, ho.1, 1e-9);
    let ln2 = std::f64::consts::LN_2;
    println!(
        "  inverted rate gain (τ_rate = −{}): measured doubling {} (R² {:.4}); linearized: {:.1} ms (rigid body), {:.1} ms (+ motor lag {:.0} ms), {:.1} ms (+ {:.0} ms loop delay)",
        ho.0,
        ms(dbl.map(|d| d.0)),
        dbl.map(|d| d.2).unwrap_or(f64::NAN),
        ln2 / pred_nolag.0 * 1e3,
        ln2 / pred0.0 * 1e3,
        tau_m * 1e3,
        ln2 / pred1.0 * 1e3,
        LOOP_DELAY_S * 1e3
    );
    rows.push(Row {
        quantity: "unstable rate loop, doubling time".into(),
        writeup: "22 ms (faster than theory)".into(),
        ours: format!(
            "{} measured; {:.1} ms predicted",
            ms(dbl.map(|d| d.0)),
            ln2 / pred1.0 * 1e3
        ),
        comment: format!(
            "{}; handout rate gain inverted (τ_rate = −{}); prediction: rigid body + motor lag + {:.0} ms delay; rigid body alone {:.1} ms{}",
            dbl.map(|d| within(d.0, 0.022, 0.3))
                .unwrap_or_else(|| "no exponential growth measured".into()),
            ho.0, LOOP_DELAY_S * 1e3, ln2 / pred_nolag.0 * 1e3,
            if ln2 / pred_nolag.0 > 0.022 * 1.3 {
                format!(
                    ": no plant makes it 22 ms — even a rigid body without motors doubles in {:.0} ms at this gain",
                    ln2 / pred_nolag.0 * 1e3
                )
            } else {
                String::new()
            }
        ),
    });
    let f4 = dir.join("unstable_rate.png");
    let lg: Vec<(f64, f64)> = upts
        .iter()
        .filter(|p| p.1.abs() > 1e-4)
        .map(|p| (p.0, p.1.abs().log2()))
        .collect();
    let fit: Vec<(f64, f64)> = match dbl {
        Some((d, _, _)) => {
            let t0 = upts
                .iter()
                .find(|p| p.1.abs() >= 0.05)
                .map(|p| p.0)
                .unwrap_or(0.0);
            let y0 = 0.05f64.log2();
            (0..50)
                .map(|i| {
                    let t = t0 + i as f64 * 0.004;
                    (t, y0 + (t - t0) / d)
                })
                .collect()
        }
        None => vec![],
    };
    plot::lines(
        &f4,
        "Inverted rate gain: pitch rate grows exponentially",
        "time from the hand-over, s",
        "log2 |pitch rate / (rad/s)|",
        &[
            plot::Series {
                label: "truth",
                points: &lg,
            },
            plot::Series {
                label: "fit (doubling time)",
                points: &fit,
            },
        ],
    )?;

    // ---- τ_rate = 0.025: 10° step, write-up angle gain, beside 0.035
    let small = with_gains(&step_config(&base, 10.0)?, wu.0, wu.1);
    let (a, _) = fly_step(&profile, &small, vec![], ctx.seed, STEP_HOLD_S);
    let fast = with_gains(&small, 0.025, wu.1);
    let (b, _) = fly_step(&profile, &fast, vec![], ctx.seed, STEP_HOLD_S);
    let (ma, mb) = (metrics(&a, 10.0), metrics(&b, 10.0));
    let r035 = dominant_root(tau_m, 0.035, wu.1, LOOP_DELAY_S);
    let r025 = dominant_root(tau_m, 0.025, wu.1, LOOP_DELAY_S);
    // loop delay at which τ_rate = 0.025 would lose stability (and what 0.035 does there)
    let mut crit = None;
    for i in 1..400 {
        let d = i as f64 * 0.5e-3;
        if dominant_root(tau_m, 0.025, wu.1, d).0 > 0.0 {
            crit = Some(d);
            break;
        }
    }
    let at_crit = crit.map(|d| dominant_root(tau_m, 0.035, wu.1, d));
    println!(
        "  τ_rate 0.025 vs 0.035 (τ_angle {}), 10° step: overshoot {:.1} % vs {:.1} %, settling {} vs {}; linearized dominant pole {:.1}±{:.1}j vs {:.1}±{:.1}j",
        wu.1, mb.overshoot_pct, ma.overshoot_pct, ms(mb.settling_s), ms(ma.settling_s), r025.0, r025.1, r035.0, r035.1
    );
    if let (Some(d), Some(r)) = (crit, at_crit) {
        println!(
            "  τ_rate 0.025 needs a loop delay of {:.1} ms to oscillate; τ_rate 0.035 at that delay: pole {:.1}±{:.1}j",
            d * 1e3, r.0, r.1
        );
    }
    rows.push(Row {
        quantity: "τ_rate = 0.025 s".into(),
        writeup: "oscillates, never converges".into(),
        ours: format!(
            "10° step overshoot {:.1} %, settles in {} (0.035: {:.1} %, {})",
            mb.overshoot_pct, ms(mb.settling_s), ma.overshoot_pct, ms(ma.settling_s)
        ),
        comment: {
            let osc = mb.settling_s.is_none();
            let settles = ma.settling_s.is_some();
            match (osc, settles) {
                (true, true) => format!(
                    "reproduced: 0.025 s does not settle within {STEP_HOLD_S} s, 0.035 s does (motor lag {:.0} ms; the linearized loop loses stability at τ_rate 0.025 s from {} of loop delay)",
                    tau_m * 1e3,
                    crit.map(|d| format!("{:.1} ms", d * 1e3)).unwrap_or_else(|| "> 200 ms".into())
                ),
                _ => format!(
                    "not reproduced ({}): with motor lag {:.0} ms the loop needs {} of loop delay before 0.025 s oscillates",
                    if osc { "0.035 s does not settle either" } else { "0.025 s settles" },
                    tau_m * 1e3,
                    crit.map(|d| format!("{:.1} ms", d * 1e3)).unwrap_or_else(|| "> 200 ms".into())
                ),
            }
        },
    });
    let f5 = dir.join("tau_rate.png");
    plot::lines(
        &f5,
        "10° pitch step: τ_rate 0.025 s vs 0.035 s (τ_angle 0.097 s)",
        "time from step, s",
        "pitch, deg",
        &[
            plot::Series {
                label: "desired",
                points: &series(&a, |r| r.pitch_des),
            },
            plot::Series {
                label: "τ_rate 0.035 (truth)",
                points: &series(&a, |r| r.pitch_true),
            },
            plot::Series {
                label: "τ_rate 0.025 (truth)",
                points: &series(&b, |r| r.pitch_true),
            },
        ],
    )?;
    for f in [&f1, &f2, &f3, &f4, &f5] {
        figures.push(f.strip_prefix(&ctx.out_dir).unwrap_or(f).to_path_buf());
    }
    let rise_hint = 2.3 * ho.1 + ho.0 + tau_m;
    text.push_str(&format!(
        "30° pitch steps in a 40 × 40 m hall (the `{}` profile otherwise unchanged, motor lag {:.0} ms), \
measured on plant truth. The write-up's step ran on the course framework's handout gains (τ_rate {}, τ_angle {} s): \
they rise in {} (mean of {} seeds {:.0} ms) against the write-up's 1.03 s, {}; an angle loop of τ alone rises in \
2.3·τ = {:.2} s and the rate loop and the motors add about their time constants ({:.2} s in all). The final gains \
(τ_rate {}, τ_angle {}) rise in {} with {:.1} % overshoot. \
The steps use the gyro-only estimate, the motors on their own lag and a 1 s velocity damping (the write-up's \
framework): with the complementary filter (ρ = {}) the accelerometer reads ≈ 0° in \
accelerated flight, the estimate decays towards it with τ = dt/ρ = {:.1} s and the controller, holding the estimate at 30°, \
tilts the vehicle past 45° {} after the step. A grid search over τ_rate × τ_angle on {} seeds chose τ_rate = {ctr}, τ_angle = {cta}.\n\n\
The inverted handout rate gain doubles the pitch rate every {} ({}); the linearized loop (rigid body, first-order motor lag, \
{:.0} ms delay) predicts {:.1} ms, and a rigid body without motor lag {:.1} ms at this gain. \
With τ_angle {} s, τ_rate = 0.025 s {} and 0.035 s {} within {STEP_HOLD_S} s of a 10° step: {}. For J·θ̈ = M with a motor lag \
τ_m the characteristic polynomial τ_m s³ + s² + s/τ_r + 1/(τ_a τ_r) is stable iff τ_a > τ_m, whatever τ_r; the loop delay \
brings τ_r in, and with τ_m = {:.0} ms against τ_a = {} s little of it is needed.\n",
        ctx.vehicle, tau_m * 1e3, ho.0, ho.1, ms(hm.rise_s), seeds.len(), hmean.0 * 1e3,
        within(hmean.0, 1.03, 0.2), 2.3 * ho.1, rise_hint,
        wu.0, wu.1, ms(wm.rise_s), wm.overshoot_pct, comp.gains.attitude_estimator.rho,
        ipc_types::TICK_S / comp.gains.attitude_estimator.rho, ms(runaway), seeds.len(),
        ms(dbl.map(|d| d.0)),
        dbl.map(|d| within(d.0, 0.022, 0.3)).unwrap_or_else(|| "no exponential growth".into()),
        LOOP_DELAY_S * 1e3, ln2 / pred1.0 * 1e3, ln2 / pred_nolag.0 * 1e3,
        wu.1,
        if mb.settling_s.is_none() { "oscillates without settling" } else { "settles" },
        if ma.settling_s.is_none() { "does not settle" } else { "settles" },
        if mb.settling_s.is_none() && ma.settling_s.is_some() {
            "the write-up's finding reproduces"
        } else {
            "the write-up's finding does not reproduce here"
        },
        tau_m * 1e3, wu.1
    ));
    Ok(Section {
        id: "control".into(),
        title: "Phase 4 — attitude control".into(),
        rows,
        text,
        figures,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tuned_step_rises_within_250_ms_with_at_most_5_percent_overshoot() {
        let profile = Profile::course();
        let cfg = with_gains(
            &step_config(&StackConfig::defaults(), 30.0).unwrap(),
            0.015,
            0.08,
        );
        for seed in [1, 2, 3] {
            let (recs, end) = fly_step(&profile, &cfg, vec![], seed, STEP_HOLD_S);
            let m = metrics(&recs, 30.0);
            assert!(m.rise_s.unwrap() <= 0.25, "seed {seed}: {m:?}");
            assert!(m.overshoot_pct <= 5.0, "seed {seed}: {m:?}");
            assert!(m.settling_s.unwrap() < 0.5, "seed {seed}: {m:?}");
            assert_eq!(end, End::Done);
        }
    }

    #[test]
    fn inverted_rate_gain_doubles_near_the_linearized_prediction() {
        let profile = Profile::course();
        let hover = with_gains(
            &step_config(&StackConfig::defaults(), 0.0)
                .unwrap()
                .with_overrides(&["mission.attitude_steps=[]".into()])
                .unwrap(),
            0.035,
            0.097,
        );
        let mut bad = hover.clone();
        bad.gains.attitude_control.tau_rate[1] = -0.035;
        let swap = vec![Swap {
            at_s: STEP_AT_S,
            config: bad,
        }];
        let (recs, _) = fly_step(&profile, &hover, swap, 1, 1.0);
        let pts: Vec<(f64, f64)> = recs
            .iter()
            .filter(|r| r.t >= 0.0)
            .map(|r| (r.t, r.rate_true))
            .collect();
        let (d, _, r2) = doubling_time(&pts, 0.05, 5.0).unwrap();
        let pred = std::f64::consts::LN_2
            / dominant_root(profile.motor.tau_up, -0.035, 0.097, LOOP_DELAY_S).0;
        assert!(r2 > 0.95, "{r2}");
        assert!(
            (d - pred).abs() < 0.3 * pred,
            "measured {d}, predicted {pred}"
        );
    }
}
