//! Phase 2 — actuator identification, from sensor samples only (never the plant's truth profile).
//!
//! 1. Motor stand: a PWM sweep, the tachometer averaged at each step → least-squares
//!    PWM = a + b·Ω, with residuals.
//! 2. Pendulum rig (hinged about body x, hanging sideways): all four rotors at a commanded speed
//!    (through the map of step 1), the accelerometer averaged once the swing has settled →
//!    β = arcsin(α/g) → static force balance m·g·sin β = ΣT (equal rotors give no hinge torque)
//!    → thrust per rotor → least-squares T = κ·Ω².
//!
//! 3. Motor stand again: PWM steps up and down, the tachometer's response fitted as a
//!    first-order lag (log-linear least squares on the normalised error between 80 % and 10 %)
//!    → the motor time constants spinning up and down.
//!
//! The mass and gravity come from the stack's vehicle.toml (a scale, not this experiment). Each
//! sweep point is a fresh power-up of the rig (a bench supply: no battery sag across the sweep);
//! the supply's voltage, as the vehicle's battery sensor reads it on the stand, is the
//! reference voltage of the PWM map (the mixer's battery compensation scales PWM by it).

use crate::plot::{self, Series, Style};
use crate::report::Section;
use crate::{mean_std, rms, sig, Ctx};
use anyhow::{Context, Result};
use ipc_types::{G0, TICK_S};
use plant::{Plant, PlantOptions, Profile, Rig};
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Default)]
pub struct Options {
    /// Write into `<config_dir>/vehicle.toml` (else `<out_dir>/vehicle.toml`).
    pub write_config: bool,
}

/// Least-squares line y = a + b·x; returns (a, b, residuals).
pub fn fit_line(x: &[f64], y: &[f64]) -> (f64, f64, Vec<f64>) {
    let n = x.len() as f64;
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let sxy: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
    let sxx: f64 = x.iter().map(|a| (a - mx) * (a - mx)).sum();
    let b = sxy / sxx;
    let a = my - b * mx;
    let r = x.iter().zip(y).map(|(xi, yi)| yi - (a + b * xi)).collect();
    (a, b, r)
}

/// Least-squares y = κ·x² (through the origin); returns (κ, residuals).
pub fn fit_quadratic(x: &[f64], y: &[f64]) -> (f64, Vec<f64>) {
    let num: f64 = x.iter().zip(y).map(|(a, b)| a * a * b).sum();
    let den: f64 = x.iter().map(|a| a.powi(4)).sum();
    let k = num / den;
    (k, x.iter().zip(y).map(|(a, b)| b - k * a * a).collect())
}

/// One motor-stand point: mean tachometer reading per rotor at a constant PWM.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct StandPoint {
    pub pwm: f64,
    pub omega: [f64; 4],
}

/// One pendulum point.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct PendulumPoint {
    pub omega_cmd: f64,
    pub pwm: f64,
    /// Accelerometer z (the axis along gravity at β = 90°), bias removed, m/s².
    pub alpha: f64,
    pub beta_deg: f64,
    /// Thrust per rotor, N.
    pub thrust: f64,
}

/// One motor step on the stand: the tachometer's mean over the rotors, from the step on.
#[derive(Debug, Clone, serde::Serialize)]
pub struct MotorStep {
    pub pwm_from: f64,
    pub pwm_to: f64,
    /// Settled speeds before and after, rad/s.
    pub omega_from: f64,
    pub omega_to: f64,
    /// Fitted time constant, s (mean of the four rotors' fits).
    pub tau: f64,
    /// (t s, mean rotor speed rad/s) from 0.1 s before the step.
    pub trace: Vec<(f64, f64)>,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct Identified {
    pub pwm_offset: f64,
    pub pwm_slope: f64,
    pub pwm_residual_rms: f64,
    pub kappa: f64,
    pub thrust_residual_rms: f64,
    /// Motor time constants spinning up and down (mean over the steps), s.
    pub motor_tau_up: f64,
    pub motor_tau_down: f64,
    /// The stand supply's voltage as the battery sensor read it (mean), V.
    pub supply_v: f64,
    /// Thrust relative to κΩ² by rotor speed: [[Ω, factor], ...].
    pub thrust_factor: Vec<[f64; 2]>,
    pub stand: Vec<StandPoint>,
    pub pendulum: Vec<PendulumPoint>,
    /// The front pair's pendulum points (above the hover range).
    pub pendulum_pair: Vec<PendulumPoint>,
    pub steps: Vec<MotorStep>,
}

/// Time constant of a first-order step response `y(t)` from `y0` to `y1`, sampled every tick
/// from the step on: least squares of ln((y1 − y)/(y1 − y0)) = −t/τ through the origin, over
/// the samples whose normalised error lies between 0.8 and 0.1 (clear of the noise at both ends).
pub fn fit_lag(y: &[f64], y0: f64, y1: f64) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for (k, v) in y.iter().enumerate() {
        let e = (y1 - v) / (y1 - y0);
        if (0.1..=0.8).contains(&e) {
            let t = k as f64 * TICK_S;
            num += t * e.ln();
            den += t * t;
        }
    }
    -den / num
}

/// Motor steps on the stand: from each PWM of `pairs` to the other, `settle_s` to settle before
/// the step and `after_s` recorded after it; the four rotors fitted one by one.
pub fn motor_steps(
    profile: &Profile,
    seed: u64,
    pairs: &[(f64, f64)],
    after_s: f64,
) -> Vec<MotorStep> {
    pairs
        .iter()
        .enumerate()
        .map(|(i, &(from, to))| {
            let mut p = Plant::for_vehicle(
                profile.clone(),
                PlantOptions {
                    seed: seed + 300 + i as u64,
                    noise: true,
                    rig: Rig::Stand,
                },
                seed,
            );
            let tacho = |f: &plant::Frame| f.tacho.expect("the stand has a tachometer").rotor_speed;
            let n_before = (1.0 / TICK_S) as usize;
            let mut before = Vec::new();
            for _ in 0..n_before {
                before.push(tacho(p.step(&[from; 4])));
            }
            let n_after = (after_s / TICK_S) as usize;
            // the command changes at the tick boundary: sample k after it is k ticks into the step
            let mut after = vec![tacho(p.frame())];
            for _ in 0..n_after {
                after.push(tacho(p.step(&[to; 4])));
            }
            let settled = |v: &[[f64; 4]], r: usize| {
                let w = &v[v.len() - v.len() / 4..];
                w.iter().map(|x| x[r]).sum::<f64>() / w.len() as f64
            };
            let mut taus = Vec::new();
            let (mut o0, mut o1) = (0.0, 0.0);
            for r in 0..4 {
                let (y0, y1) = (settled(&before, r), settled(&after, r));
                let y: Vec<f64> = after.iter().map(|x| x[r]).collect();
                taus.push(fit_lag(&y, y0, y1));
                o0 += y0 / 4.0;
                o1 += y1 / 4.0;
            }
            let mean = |x: &[f64; 4]| x.iter().sum::<f64>() / 4.0;
            let lead = (0.1 / TICK_S) as usize;
            let trace = before[before.len() - lead..]
                .iter()
                .enumerate()
                .map(|(k, x)| ((k as f64 - lead as f64) * TICK_S, mean(x)))
                .chain(
                    after
                        .iter()
                        .enumerate()
                        .map(|(k, x)| (k as f64 * TICK_S, mean(x))),
                )
                .collect();
            MotorStep {
                pwm_from: from,
                pwm_to: to,
                omega_from: o0,
                omega_to: o1,
                tau: taus.iter().sum::<f64>() / 4.0,
                trace,
            }
        })
        .collect()
}

/// The stand supply's voltage as the battery sensor reads it (mean over one second).
pub fn supply_voltage(profile: &Profile, seed: u64) -> f64 {
    let mut p = Plant::for_vehicle(
        profile.clone(),
        PlantOptions {
            seed: seed + 400,
            noise: true,
            rig: Rig::Stand,
        },
        seed,
    );
    let v: Vec<f64> = (0..(1.0 / TICK_S) as usize)
        .filter_map(|_| p.step(&[0.0; 4]).battery.map(|b| b.voltage_v))
        .collect();
    v.iter().sum::<f64>() / v.len() as f64
}

/// Motor-stand sweep. `settle_s` after each change, then `avg_s` of tachometer samples.
pub fn stand_sweep(
    profile: &Profile,
    seed: u64,
    pwms: &[f64],
    settle_s: f64,
    avg_s: f64,
) -> Vec<StandPoint> {
    pwms.iter()
        .enumerate()
        .map(|(i, &pwm)| {
            let mut p = Plant::for_vehicle(
                profile.clone(),
                PlantOptions {
                    seed: seed + i as u64,
                    noise: true,
                    rig: Rig::Stand,
                },
                seed,
            );
            for _ in 0..(settle_s / TICK_S).round() as usize {
                p.step(&[pwm; 4]);
            }
            let n = (avg_s / TICK_S).round() as usize;
            let mut sum = [0.0; 4];
            for _ in 0..n {
                let f = p.step(&[pwm; 4]);
                let t = f.tacho.expect("the stand has a tachometer");
                for r in 0..4 {
                    sum[r] += t.rotor_speed[r];
                }
            }
            StandPoint {
                pwm,
                omega: sum.map(|s| s / n as f64),
            }
        })
        .collect()
}

/// Pendulum: per commanded rotor speed, the settled accelerometer → β → thrust per rotor, with
/// all four rotors (`rotors` = 4) or the front pair alone (2: rotors 1 and 2, which make no
/// torque about the hinge either, and each carries half the weight at β = 90°: thrust up to
/// twice the hover's per rotor).
#[allow(clippy::too_many_arguments)]
pub fn pendulum_sweep(
    profile: &Profile,
    seed: u64,
    rotors: usize,
    omegas: &[f64],
    pwm_of: impl Fn(f64) -> f64,
    mass: f64,
    gravity: f64,
    settle_s: f64,
    avg_s: f64,
) -> Vec<PendulumPoint> {
    omegas
        .iter()
        .enumerate()
        .map(|(i, &om)| {
            let mut p = Plant::for_vehicle(
                profile.clone(),
                PlantOptions {
                    seed: seed + 100 + i as u64,
                    noise: true,
                    rig: Rig::Pendulum,
                },
                seed,
            );
            // motors off, hanging at β = 0: the accelerometer's z offset (it should read 0)
            let n0 = (0.5 / TICK_S) as usize;
            let mut z0 = 0.0;
            for _ in 0..n0 {
                z0 += p.step(&[0.0; 4]).imu.accel_g[2] * G0 / n0 as f64;
            }
            let pwm = pwm_of(om);
            let cmd = if rotors == 2 {
                [pwm, pwm, 0.0, 0.0]
            } else {
                [pwm; 4]
            };
            for _ in 0..(settle_s / TICK_S).round() as usize {
                p.step(&cmd);
            }
            let n = (avg_s / TICK_S).round() as usize;
            let z: Vec<f64> = (0..n)
                .map(|_| p.step(&cmd).imu.accel_g[2] * G0 - z0)
                .collect();
            let alpha = mean_std(&z).0;
            let beta = (alpha / gravity).clamp(-1.0, 1.0).asin();
            // hinge moment balance: l·ΣT = m·g·l·sin β (equal rotors: no torque about the hinge)
            let thrust = mass * gravity * beta.sin() / rotors as f64;
            PendulumPoint {
                omega_cmd: om,
                pwm,
                alpha,
                beta_deg: beta.to_degrees(),
                thrust,
            }
        })
        .collect()
}

/// The whole identification against a plant profile (only its sensor samples are read).
pub fn identify(profile: &Profile, mass: f64, gravity: f64, seed: u64, quick: bool) -> Identified {
    let n_stand = if quick { 10 } else { 20 };
    let pwms: Vec<f64> = (0..n_stand)
        .map(|i| 20.0 + 230.0 * i as f64 / (n_stand - 1) as f64)
        .collect();
    let stand = stand_sweep(profile, seed, &pwms, 1.0, if quick { 0.4 } else { 1.0 });
    let (mut x, mut y) = (Vec::new(), Vec::new());
    for p in &stand {
        for o in p.omega {
            // a stopped rotor (dead band) carries no information on the line
            if o > 50.0 {
                x.push(o);
                y.push(p.pwm);
            }
        }
    }
    let (a, b, res) = fit_line(&x, &y);
    // pendulum speeds: up to 95 % of the weight on the four rotors (β ≤ ~72°), from the stack's
    // present κ guess only to place the points (the fit does not depend on it)
    let om_weight = |k: f64| (mass * gravity / (4.0 * k)).sqrt();
    // first guess of κ: a coarse pendulum point at mid throttle
    let om_mid = (127.0 - a) / b;
    let probe = pendulum_sweep(
        profile,
        seed + 50,
        4,
        &[om_mid * 0.6],
        |o| a + b * o,
        mass,
        gravity,
        2.0,
        0.5,
    );
    let k0 = probe[0].thrust / (om_mid * 0.6).powi(2);
    let om_top = om_weight(k0) * 0.95f64.sqrt();
    let n_p = if quick { 6 } else { 12 };
    let omegas: Vec<f64> = (0..n_p)
        .map(|i| om_top * (0.45 + 0.55 * i as f64 / (n_p - 1) as f64))
        .collect();
    let pend = pendulum_sweep(
        profile,
        seed,
        4,
        &omegas,
        |o| a + b * o,
        mass,
        gravity,
        2.5,
        if quick { 1.0 } else { 2.0 },
    );
    // κ from the lower half of the sweep (up to 0.7 of the hover speed's top): the thrust of
    // the upper points may already fall short of κΩ² (a high-throttle loss), which a fit
    // through all of them would fold into κ; they enter the thrust curve instead
    let low = |p: &&PendulumPoint| p.omega_cmd <= 0.7 * om_top;
    let om: Vec<f64> = pend.iter().filter(low).map(|p| p.omega_cmd).collect();
    let th: Vec<f64> = pend.iter().filter(low).map(|p| p.thrust).collect();
    let (kappa, tres) = fit_quadratic(&om, &th);
    let fit_top = om.iter().cloned().fold(0.0, f64::max);
    // above the hover range: the front pair alone, up to 95 % of half the weight per rotor
    let om_top2 = (0.95 * mass * gravity / (2.0 * kappa)).sqrt();
    let n_p2 = if quick { 4 } else { 8 };
    let omegas2: Vec<f64> = (0..n_p2)
        .map(|i| om_top * 0.9 + (om_top2 - om_top * 0.9) * i as f64 / (n_p2 - 1) as f64)
        .collect();
    let pend2 = pendulum_sweep(
        profile,
        seed + 200,
        2,
        &omegas2,
        |o| a + b * o,
        mass,
        gravity,
        2.5,
        if quick { 1.0 } else { 2.0 },
    );
    // the thrust relative to κΩ²: 1 at the top of the fit's range (by construction), then the
    // upper points of the four-rotor sweep, then the front pair's
    let factor = |p: &PendulumPoint| [p.omega_cmd, p.thrust / (kappa * p.omega_cmd * p.omega_cmd)];
    let mut thrust_factor = vec![[fit_top, 1.0]];
    thrust_factor.extend(pend.iter().filter(|p| !low(p)).map(factor));
    thrust_factor.extend(
        pend2
            .iter()
            .filter(|p| p.omega_cmd > om_top + 20.0)
            .map(factor),
    );
    // motor lag: steps between a quarter and three quarters of the throttle, up and down
    let pairs: Vec<(f64, f64)> = if quick {
        vec![(90.0, 200.0), (200.0, 90.0)]
    } else {
        vec![
            (90.0, 200.0),
            (200.0, 90.0),
            (110.0, 170.0),
            (170.0, 110.0),
            (70.0, 230.0),
            (230.0, 70.0),
        ]
    };
    // recorded long enough to settle the slowest motors of the class (140 ms: the last quarter
    // of 1.5 s is 8-11 time constants after the step; 0.6 s left 140 ms motors 4 % short of
    // their final speed and their lag 9 % short)
    let steps = motor_steps(profile, seed, &pairs, 1.5);
    let mean_tau = |up: bool| {
        let t: Vec<f64> = steps
            .iter()
            .filter(|s| (s.pwm_to > s.pwm_from) == up)
            .map(|s| s.tau)
            .collect();
        t.iter().sum::<f64>() / t.len() as f64
    };
    Identified {
        pwm_offset: a,
        pwm_slope: b,
        pwm_residual_rms: rms(&res),
        kappa,
        thrust_residual_rms: rms(&tres),
        motor_tau_up: mean_tau(true),
        motor_tau_down: mean_tau(false),
        supply_v: supply_voltage(profile, seed),
        thrust_factor,
        stand,
        pendulum: pend,
        pendulum_pair: pend2,
        steps,
    }
}

/// Replaces the values of `key = value` lines of a flat TOML text, keeping comments and every
/// other line; a key that is not there is an error.
pub fn set_keys(text: &str, values: &[(&str, String)]) -> Result<String> {
    let mut out = String::with_capacity(text.len());
    let mut seen = vec![false; values.len()];
    for line in text.split_inclusive('\n') {
        let trimmed = line.trim_start();
        let mut replaced = false;
        for (i, (k, v)) in values.iter().enumerate() {
            let rest = match trimmed.strip_prefix(k) {
                Some(r) => r,
                None => continue,
            };
            if !rest.trim_start().starts_with('=') {
                continue;
            }
            // keep a trailing comment (only for values without '#' inside strings)
            let after_eq = &rest.trim_start()[1..];
            let comment = if after_eq.trim_start().starts_with('"') {
                let body = after_eq.trim_start();
                body[1..]
                    .find('"')
                    .map(|e| &body[e + 2..])
                    .and_then(|t| t.find('#').map(|c| t[c..].trim_end().to_string()))
            } else {
                after_eq
                    .find('#')
                    .map(|c| after_eq[c..].trim_end().to_string())
            };
            let indent = &line[..line.len() - trimmed.len()];
            let head = format!("{indent}{k} = {v}");
            match comment {
                Some(c) => out.push_str(&format!(
                    "{head:<30}{}{c}\n",
                    if head.len() >= 30 { " " } else { "" }
                )),
                None => out.push_str(&format!("{head}\n")),
            }
            seen[i] = true;
            replaced = true;
            break;
        }
        if !replaced {
            out.push_str(line);
        }
    }
    if let Some(i) = seen.iter().position(|s| !s) {
        anyhow::bail!("vehicle.toml has no key `{}`", values[i].0);
    }
    Ok(out)
}

/// Writes the identified values into a copy of `base` (vehicle.toml text) at `target`; the result
/// is parsed back as the stack's `Vehicle` before it is written.
pub fn write_vehicle(base: &str, id: &Identified, vehicle: &str, target: &Path) -> Result<()> {
    let text = set_keys(
        base,
        &[
            ("pwm_offset", format!("{:.4}", id.pwm_offset)),
            ("pwm_slope", format!("{:.6}", id.pwm_slope)),
            ("kappa", format!("{:.5e}", id.kappa)),
            (
                "thrust_factor",
                format!(
                    "[{}]",
                    id.thrust_factor
                        .iter()
                        .map(|p| format!("[{:.1}, {:.4}]", p[0], p[1]))
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            ),
            ("motor_tau_up", format!("{:.4}", id.motor_tau_up)),
            ("motor_tau_down", format!("{:.4}", id.motor_tau_down)),
            ("battery_ref_v", format!("{:.3}", id.supply_v)),
            (
                "provenance",
                format!(
                    "\"experiment identify: motor-stand sweep ({} points), pendulum ({} points) and {} motor steps on plant `{}`\"",
                    id.stand.len(),
                    id.pendulum.len(),
                    id.steps.len(),
                    vehicle.replace('"', "'")
                ),
            ),
        ],
    )?;
    let v: quad_config::Vehicle = quad_config::parse_toml(&text, &target.display().to_string())?;
    anyhow::ensure!(
        ((v.kappa - id.kappa) / id.kappa).abs() < 1e-4 && v.pwm_offset.to_bits() != 0,
        "vehicle.toml round trip lost κ"
    );
    if let Some(d) = target.parent() {
        std::fs::create_dir_all(d)?;
    }
    std::fs::write(target, text).with_context(|| format!("writing {}", target.display()))?;
    Ok(())
}

pub fn run(ctx: &Ctx) -> Result<Section> {
    run_with(ctx, &Options::default())
}

pub fn run_with(ctx: &Ctx, opts: &Options) -> Result<Section> {
    let profile = crate::world(ctx)?;
    let cfg = crate::stack_config(ctx)?;
    let (mass, g) = (cfg.vehicle.mass, cfg.vehicle.gravity);
    let id = identify(&profile, mass, g, ctx.seed, ctx.quick);

    // vehicle.toml
    let base_path = ctx.config_dir.join("vehicle.toml");
    let base = std::fs::read_to_string(&base_path)
        .with_context(|| format!("reading {}", base_path.display()))?;
    let target: PathBuf = if opts.write_config {
        base_path.clone()
    } else {
        ctx.out_dir.join("vehicle.toml")
    };
    write_vehicle(&base, &id, &ctx.vehicle, &target)?;
    // (the report names the file by its last two components: the same on every machine)
    let shown: PathBuf = target
        .components()
        .rev()
        .take(2)
        .collect::<Vec<_>>()
        .into_iter()
        .rev()
        .collect();

    // figures
    let out = &ctx.out_dir;
    let figs = [
        "identify_pwm_speed.png",
        "identify_thrust_speed.png",
        "identify_pwm_residuals.png",
        "identify_motor_steps.png",
    ];
    let meas: Vec<(f64, f64)> = id
        .stand
        .iter()
        .flat_map(|p| p.omega.iter().map(move |o| (*o, p.pwm)))
        .collect();
    let (o_lo, o_hi) = meas.iter().fold((f64::INFINITY, 0.0f64), |(l, h), p| {
        (l.min(p.0), h.max(p.0))
    });
    let line: Vec<(f64, f64)> = (0..=50)
        .map(|i| o_lo + (o_hi - o_lo) * i as f64 / 50.0)
        .map(|o| (o, id.pwm_offset + id.pwm_slope * o))
        .collect();
    let l1 = format!("fit PWM = {:.2} + {:.4}·Ω", id.pwm_offset, id.pwm_slope);
    plot::mixed(
        &out.join(figs[0]),
        "Motor stand: commanded PWM vs measured rotor speed",
        "rotor speed Ω [rad/s] (tachometer)",
        "PWM command",
        &[
            (
                Series {
                    label: "measured (4 rotors)",
                    points: &meas,
                },
                Style::Points,
            ),
            (
                Series {
                    label: &l1,
                    points: &line,
                },
                Style::Lines,
            ),
        ],
    )?;
    let tp: Vec<(f64, f64)> = id
        .pendulum
        .iter()
        .map(|p| (p.omega_cmd, p.thrust * 1e3))
        .collect();
    let tp2: Vec<(f64, f64)> = id
        .pendulum_pair
        .iter()
        .map(|p| (p.omega_cmd, p.thrust * 1e3))
        .collect();
    let om_max = id
        .pendulum
        .iter()
        .chain(&id.pendulum_pair)
        .map(|p| p.omega_cmd)
        .fold(0.0, f64::max);
    let tl: Vec<(f64, f64)> = (0..=50)
        .map(|i| om_max * i as f64 / 50.0)
        .map(|o| (o, id.kappa * o * o * 1e3))
        .collect();
    let l2 = format!("fit T = {:.4e}·Ω²", id.kappa);
    plot::mixed(
        &out.join(figs[1]),
        "Pendulum: thrust per rotor vs rotor speed",
        "rotor speed Ω [rad/s]",
        "thrust per rotor [mN]",
        &[
            (
                Series {
                    label: "from β = arcsin(α/g), four rotors",
                    points: &tp,
                },
                Style::Points,
            ),
            (
                Series {
                    label: "front pair alone (above hover)",
                    points: &tp2,
                },
                Style::Points,
            ),
            (
                Series {
                    label: &l2,
                    points: &tl,
                },
                Style::Lines,
            ),
        ],
    )?;
    let resid: Vec<(f64, f64)> = meas
        .iter()
        .map(|(o, p)| (*o, p - (id.pwm_offset + id.pwm_slope * o)))
        .collect();
    plot::points(
        &out.join(figs[2]),
        "Motor stand: residuals of the linear fit",
        "rotor speed Ω [rad/s]",
        "PWM residual",
        &[Series {
            label: "residual",
            points: &resid,
        }],
    )?;

    // the first step up and down with their fitted lags
    let mut step_series: Vec<(String, Vec<(f64, f64)>, Style)> = Vec::new();
    for st in id.steps.iter().take(2) {
        let dir = if st.pwm_to > st.pwm_from {
            "up"
        } else {
            "down"
        };
        step_series.push((
            format!(
                "PWM {:.0} → {:.0} (tachometer, mean of 4)",
                st.pwm_from, st.pwm_to
            ),
            st.trace.clone(),
            Style::Points,
        ));
        let fit: Vec<(f64, f64)> = (0..=60)
            .map(|i| i as f64 * 0.01)
            .map(|t| {
                (
                    t,
                    st.omega_to + (st.omega_from - st.omega_to) * (-t / st.tau).exp(),
                )
            })
            .collect();
        step_series.push((
            format!("fit, τ {dir} = {:.1} ms", st.tau * 1e3),
            fit,
            Style::Lines,
        ));
    }
    let series: Vec<(Series, Style)> = step_series
        .iter()
        .map(|(l, p, st)| {
            (
                Series {
                    label: l,
                    points: p,
                },
                *st,
            )
        })
        .collect();
    plot::mixed(
        &out.join(figs[3]),
        "Motor stand: PWM steps and their first-order fits",
        "time from the step [s]",
        "rotor speed Ω [rad/s]",
        &series,
    )?;

    let mut s = Section::new("identify", "Phase 2 — actuator identification");
    let truth_note = |ours: f64, label: &str| {
        format!("{label}; written to {}", shown.display())
            + if ours.is_finite() {
                ""
            } else {
                " (not finite!)"
            }
    };
    s.row(
        "PWM offset a",
        "−69.33",
        sig(id.pwm_offset, 5),
        &truth_note(id.pwm_offset, "least squares over the stand sweep"),
    );
    s.row(
        "PWM slope b [PWM/(rad/s)]",
        "0.145",
        sig(id.pwm_slope, 5),
        "",
    );
    s.row(
        "PWM fit residual RMS",
        "small (friction, dead band)",
        sig(id.pwm_residual_rms, 3),
        "tachometer noise, rotor jitter",
    );
    s.row(
        "κ = C_T·ρ [N/(rad/s)²]",
        "3.8493e-8 (course chain)",
        format!("{:.4e}", id.kappa),
        &truth_note(id.kappa, "T = κΩ² through the origin"),
    );
    s.row(
        "thrust fit residual RMS [mN]",
        "—",
        sig(id.thrust_residual_rms * 1e3, 3),
        "",
    );
    let top = id.thrust_factor.last().copied().unwrap_or([0.0, 1.0]);
    s.row(
        "thrust above hover, relative to κΩ²",
        "—",
        format!("{:.3} at {:.0} rad/s", top[1], top[0]),
        "front pair on the pendulum; the mixer inverts the measured curve",
    );
    s.row(
        "motor lag τ up / down [ms]",
        "—",
        format!(
            "{:.1} / {:.1}",
            id.motor_tau_up * 1e3,
            id.motor_tau_down * 1e3
        ),
        &format!(
            "{} PWM steps on the stand, log-linear fit per rotor; written to {} (the attitude \
             gains follow it)",
            id.steps.len(),
            shown.display()
        ),
    );
    s.row(
        "supply voltage of the map [V]",
        "—",
        format!("{:.3}", id.supply_v),
        "the stand's supply as the battery sensor reads it: the mixer's compensation reference",
    );
    let bmax = id.pendulum.iter().map(|p| p.beta_deg).fold(0.0, f64::max);
    let bmin = id.pendulum.iter().map(|p| p.beta_deg).fold(90.0, f64::min);
    s.row(
        "pendulum tilt range β [deg]",
        "—",
        format!("{} … {}", sig(bmin, 3), sig(bmax, 3)),
        "steady tilt per commanded speed",
    );
    s.text = format!(
        "Plant `{}`. Motor stand: {} PWM steps from 20 to 250, each from a fresh power-up, 1 s to \
         settle then the tachometer averaged. Pendulum: {} rotor speeds commanded through the \
         fitted PWM map, 2.5 s to settle, the accelerometer's z channel averaged (its offset \
         measured with motors off at β = 0 and removed), β = arcsin(α/g), thrust per rotor = \
         m·g·sin β / 4 with m = {mass} kg from vehicle.toml. Motor lag: {} PWM steps on the stand \
         (up and down between a quarter and nine tenths of the throttle), 1 s to settle, then the \
         tachometer from the step on; each rotor's response fitted as a first-order lag by least \
         squares of ln((Ω∞ − Ω)/(Ω∞ − Ω₀)) against t between 80 % and 10 % of the error. The \
         identified values were written to `{}` (other keys and comments kept).\n",
        ctx.vehicle,
        id.stand.len(),
        id.pendulum.len(),
        id.steps.len(),
        shown.display()
    );
    s.figures = figs.iter().map(|f| f.into()).collect();
    std::fs::write(
        out.join("identify_data.json"),
        serde_json::to_string(&id)?, // the raw measurements: compact
    )?;
    Ok(s)
}
