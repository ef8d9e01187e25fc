//! Phase 5 — height and flow: the tilt-corrected range height h = d·cos φ·cos θ against the raw
//! slant range, and the optical-flow velocity with and without rotation compensation, on the
//! plant against its truth.
//!
//! Both tests fly the stack in the hall (see [`crate::control::hall`]) at the write-up's 0.5 m,
//! with scripted attitude steps of the commander (`mission.attitude_steps`): a held 30° tilt
//! accelerates the vehicle at 5.7 m/s², so the vehicle cannot be held still and tilted in flight
//! the way the write-up held it by hand. Every estimator variant runs as a *shadow* beside the
//! flying stack: it is stepped on the same attitude estimate, range and flow samples as the
//! stack's height/flow stage, and its output is only recorded, so the variants are compared on
//! identical data and the flight itself is the default stack's.
//!
//! * **Tilt** (±30° in pitch, then in roll, 0.6 s each): the estimator with
//!   `height_flow.tilt_correction` on (the stack's) and off, against the true height. The
//!   attitude estimator integrates the gyro only in this flight (as in phase 4): in accelerated
//!   flight the accelerometer reads ≈ 0° tilt and the complementary filter would pull the estimate
//!   towards level during a held 30° tilt; the write-up held the vehicle by hand, where the
//!   accelerometer agrees with the tilt. A second flight *flies* with the correction off to show
//!   what the uncorrected height does to the height loop.
//! * **Flow** (default stack, complementary filter): a scripted translation (±8° pairs, 0.5 s each:
//!   forward, stop, left, stop) and a scripted rotation (±15° pitch, then roll, alternating every 0.2 s),
//!   with the rotation compensation off (`height_flow.gyro_compensation = false`), the write-up's
//!   gyro ([`heightflow::Compensation::Gyro`]) and the attitude-estimate rate
//!   ([`heightflow::Compensation::Attitude`], `flow_rotation = "attitude"`, flown here; the stack's
//!   default is the gyro since this experiment), against the true body-frame
//!   horizontal velocity (what v_b = (ω − σ)·Δ recovers).

use crate::control::hall;
use crate::flight::{End, Flight};
use crate::report::Section;
use crate::{plot, rms, sig, Ctx};
use anyhow::{ensure, Result};
use heightflow::{Compensation, Estimator};
use ipc_types::HeightEst;
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use plant::{PlantOptions, Profile, Rig};
use quad_config::StackConfig;

/// Hold height, m (the write-up's).
pub const HOLD_H: f64 = 0.5;
/// Tilt of the height test, deg (the write-up's ±30°).
pub const TILT_DEG: f64 = 30.0;
/// How long each tilt is held, s.
pub const TILT_HOLD_S: f64 = 0.6;
/// A sample counts as "at ±30°" when the true tilt is at least this, deg.
pub const AT_TILT_DEG: f64 = 25.0;
/// Granularity of the scripted steps of the flow test, s (`mission.step_hold_s`).
const FLOW_STEP_S: f64 = 0.1;

/// Time windows of the flow test (seconds after HOVER began).
pub const TRANSLATION: (f64, f64) = (2.0, 8.0);
pub const ROTATION: (f64, f64) = (12.0, 16.8);

/// One published height/flow tick of a flight (time since HOVER began).
#[derive(Debug, Clone, Copy, Default)]
pub struct Rec {
    pub t: f64,
    pub h_true: f64,
    pub vz_true: f64,
    /// True tilt from vertical, deg.
    pub tilt_true: f64,
    pub roll_true: f64,
    pub pitch_true: f64,
    pub roll_est: f64,
    pub pitch_est: f64,
    /// Raw range (slant distance), m.
    pub range_raw: f64,
    /// The flying stack's estimate (height, vz, v_body).
    pub stack: HeightEst,
    /// Shadow with tilt correction off (tilt test) / compensation off (flow test).
    pub off: HeightEst,
    /// Shadow with the gyro compensation (flow test; = stack in the tilt test).
    pub gyro: HeightEst,
    /// Calibrated gyro roll/pitch rate, rad/s.
    pub gyro_rates: [f64; 2],
    /// Raw flow (σ1, σ2), rad/s, and whether it was valid.
    pub flow: [f64; 2],
    pub flow_valid: bool,
    /// True horizontal velocity in body axes, m/s.
    pub v_true: [f64; 2],
}

/// A flight with shadow estimators.
pub struct Run {
    pub recs: Vec<Rec>,
    pub end: End,
    /// The stack's own estimate was bit-identical to a shadow built like it on every tick.
    pub shadow_matches_stack: bool,
}

fn body_velocity(q: [f64; 4], v: [f64; 3]) -> [f64; 2] {
    let q = UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]));
    let b = q.inverse_transform_vector(&Vector3::new(v[0], v[1], v[2]));
    [b.x, b.y]
}

/// Flies `cfg` in the hall; `off` and `gyro` are the shadow estimators recorded beside the stack.
fn fly(
    profile: &Profile,
    cfg: &StackConfig,
    seed: u64,
    mut off: Estimator,
    mut gyro: Estimator,
) -> Run {
    let f = Flight::new(
        hall(profile),
        PlantOptions {
            seed,
            noise: true,
            rig: Rig::Free,
        },
        cfg.clone(),
        cfg.gains.mission.hover_s + 20.0,
    );
    // a shadow built exactly like the stack's stage: must agree bit for bit (a check that the
    // shadows see the stage's inputs)
    let mut same = Estimator::new(cfg);
    let mut matches = true;
    let mut recs = Vec::new();
    let (end, _) = f.fly(|k| {
        let (att, range, flow) = (&k.out.attitude, k.frame.range, k.frame.flow);
        let o = off.step(att, range.as_ref(), flow.as_ref());
        let g = gyro.step(att, range.as_ref(), flow.as_ref());
        let s = same.step(att, range.as_ref(), flow.as_ref());
        let Some(h) = k.out.height else { return };
        matches &= s.map(|s| s.height == h.height && s.v_body == h.v_body) == Some(true);
        if k.t_hover < 0.0 {
            return;
        }
        let tr = &k.frame.truth;
        let up = {
            let q = UnitQuaternion::from_quaternion(Quaternion::new(
                tr.quaternion[0],
                tr.quaternion[1],
                tr.quaternion[2],
                tr.quaternion[3],
            ));
            q.transform_vector(&Vector3::z()).z
        };
        recs.push(Rec {
            t: k.t_hover,
            h_true: tr.position[2],
            vz_true: tr.velocity[2],
            tilt_true: up.clamp(-1.0, 1.0).acos().to_degrees(),
            roll_true: tr.euler[0].to_degrees(),
            pitch_true: tr.euler[1].to_degrees(),
            roll_est: att.euler[0].to_degrees(),
            pitch_est: att.euler[1].to_degrees(),
            range_raw: h.range_raw,
            stack: h,
            off: o.unwrap_or_default(),
            gyro: g.unwrap_or_default(),
            gyro_rates: [k.out.imu.gyro[0], k.out.imu.gyro[1]],
            flow: flow.map(|f| f.flow_rad_s).unwrap_or([f64::NAN; 2]),
            flow_valid: flow.map(|f| f.valid == 1).unwrap_or(false),
            v_true: body_velocity(tr.quaternion, tr.velocity),
        });
    });
    Run {
        recs,
        end,
        shadow_matches_stack: matches,
    }
}

/// Mission of the tilt test: hover at 0.5 m, +30°/−30° in pitch, then in roll.
pub fn tilt_config(base: &StackConfig, tilt_correction: bool) -> Result<StackConfig> {
    let t = TILT_DEG;
    base.with_overrides(&[
        "attitude_estimator.mode=\"gyro_only\"".into(),
        format!("mission.takeoff_height={HOLD_H}"),
        "mission.hover_s=12.0".into(),
        format!(
            "mission.attitude_steps=[[3.0, 0.0, {t}], [{}, 0.0, {}], [6.0, {t}, 0.0], [{}, {}, 0.0]]",
            3.0 + TILT_HOLD_S,
            -t,
            6.0 + TILT_HOLD_S,
            -t
        ),
        format!("mission.step_hold_s={TILT_HOLD_S}"),
        format!("height_flow.tilt_correction={tilt_correction}"),
    ])
}

/// The steps of the flow test: [t, roll, pitch] every [`FLOW_STEP_S`].
fn flow_steps() -> Vec<[f64; 3]> {
    let mut s = Vec::new();
    let hold = |from: f64, to: f64, roll: f64, pitch: f64, s: &mut Vec<[f64; 3]>| {
        let n = ((to - from) / FLOW_STEP_S).round() as usize;
        for i in 0..n {
            s.push([from + i as f64 * FLOW_STEP_S, roll, pitch]);
        }
    };
    // translation: forward and stop, then left and stop (roll < 0 accelerates +y)
    hold(2.0, 2.5, 0.0, 8.0, &mut s);
    hold(2.5, 3.0, 0.0, -8.0, &mut s);
    hold(5.0, 5.5, -8.0, 0.0, &mut s);
    hold(5.5, 6.0, 8.0, 0.0, &mut s);
    // rotation: ±15° alternating every 0.2 s, pitch then roll
    for i in 0..12 {
        let a = if i % 2 == 0 { 15.0 } else { -15.0 };
        let t = ROTATION.0 + i as f64 * 0.2;
        hold(t, t + 0.2, 0.0, a, &mut s);
        let t = ROTATION.0 + 2.6 + i as f64 * 0.2;
        hold(t, t + 0.2, a, 0.0, &mut s);
    }
    s
}

pub fn flow_config(base: &StackConfig) -> Result<StackConfig> {
    let steps = flow_steps()
        .iter()
        .map(|s| format!("[{}, {}, {}]", s[0], s[1], s[2]))
        .collect::<Vec<_>>()
        .join(", ");
    base.with_overrides(&[
        format!("mission.takeoff_height={HOLD_H}"),
        "mission.hover_s=19.0".into(),
        format!("mission.attitude_steps=[{steps}]"),
        format!("mission.step_hold_s={FLOW_STEP_S}"),
    ])
}

/// Height errors of the tilt test.
#[derive(Debug, Clone, Copy)]
pub struct TiltMetrics {
    /// Samples at ≥ [`AT_TILT_DEG`] of true tilt.
    pub n_at_tilt: usize,
    /// Largest true tilt, deg.
    pub max_tilt_deg: f64,
    /// RMS height error at tilt, corrected / uncorrected estimator, m.
    pub rms_corrected: f64,
    pub rms_raw: f64,
    /// Mean signed error at tilt of the uncorrected estimator, m (> 0: reads high).
    pub mean_raw: f64,
    /// What geometry predicts for it: mean of h·(1/cos tilt − 1) over the same samples, m.
    pub predicted_raw: f64,
    /// RMS over the whole hover (level and tilted), m.
    pub rms_corrected_all: f64,
    pub rms_raw_all: f64,
    /// RMS vertical-velocity error over the hover, m/s.
    pub rms_vz: f64,
}

pub fn tilt_metrics(recs: &[Rec]) -> TiltMetrics {
    let at: Vec<&Rec> = recs.iter().filter(|r| r.tilt_true >= AT_TILT_DEG).collect();
    let e = |v: &[&Rec], f: &dyn Fn(&Rec) -> f64| rms(&v.iter().map(|r| f(r)).collect::<Vec<_>>());
    let all: Vec<&Rec> = recs.iter().collect();
    let n = at.len().max(1) as f64;
    TiltMetrics {
        n_at_tilt: at.len(),
        max_tilt_deg: recs.iter().map(|r| r.tilt_true).fold(0.0, f64::max),
        rms_corrected: e(&at, &|r| r.stack.height - r.h_true),
        rms_raw: e(&at, &|r| r.off.height - r.h_true),
        mean_raw: at.iter().map(|r| r.off.height - r.h_true).sum::<f64>() / n,
        predicted_raw: at
            .iter()
            .map(|r| r.h_true * (1.0 / r.tilt_true.to_radians().cos() - 1.0))
            .sum::<f64>()
            / n,
        rms_corrected_all: e(&all, &|r| r.stack.height - r.h_true),
        rms_raw_all: e(&all, &|r| r.off.height - r.h_true),
        rms_vz: e(&all, &|r| r.stack.vz - r.vz_true),
    }
}

/// Velocity errors of the flow test in a window: RMS over both axes, m/s.
#[derive(Debug, Clone, Copy)]
pub struct FlowMetrics {
    pub none: f64,
    pub gyro: f64,
    pub attitude: f64,
    /// RMS of the true velocity (scale), m/s.
    pub truth: f64,
    /// RMS of the roll/pitch gyro rate, rad/s.
    pub rate: f64,
    /// RMS of the roll/pitch estimate's error against truth, deg.
    pub att_err_deg: f64,
}

pub fn flow_metrics(recs: &[Rec], window: (f64, f64)) -> FlowMetrics {
    let w: Vec<&Rec> = recs
        .iter()
        .filter(|r| r.t >= window.0 && r.t < window.1)
        .collect();
    let err = |f: &dyn Fn(&Rec) -> [f64; 2]| {
        rms(&w
            .iter()
            .flat_map(|r| {
                let v = f(r);
                [v[0] - r.v_true[0], v[1] - r.v_true[1]]
            })
            .collect::<Vec<_>>())
    };
    FlowMetrics {
        none: err(&|r| r.off.v_body),
        gyro: err(&|r| r.gyro.v_body),
        attitude: err(&|r| r.stack.v_body),
        truth: rms(&w.iter().flat_map(|r| r.v_true).collect::<Vec<_>>()),
        rate: rms(&w.iter().flat_map(|r| r.gyro_rates).collect::<Vec<_>>()),
        att_err_deg: rms(&w
            .iter()
            .flat_map(|r| [r.roll_est - r.roll_true, r.pitch_est - r.pitch_true])
            .collect::<Vec<_>>()),
    }
}

/// The tilt test: flies with the correction on, the uncorrected estimator as shadow.
pub fn tilt_run(profile: &Profile, base: &StackConfig, seed: u64) -> Result<Run> {
    let cfg = tilt_config(base, true)?;
    let off = Estimator::new(&tilt_config(base, false)?);
    let gyro = Estimator::new(&cfg);
    let run = fly(profile, &cfg, seed, off, gyro);
    ensure!(run.shadow_matches_stack, "tilt test: shadow ≠ stack stage");
    ensure!(run.end == End::Done, "tilt test ended {:?}", run.end);
    Ok(run)
}

/// The flow test: flies the stack with the attitude-rate compensation; shadows without
/// compensation and with the gyro (the stack's default).
pub fn flow_run(profile: &Profile, base: &StackConfig, seed: u64) -> Result<Run> {
    let cfg =
        flow_config(base)?.with_overrides(&["height_flow.flow_rotation=\"attitude\"".into()])?;
    ensure!(
        cfg.gains.height_flow.gyro_compensation,
        "the flow test expects the stack's rotation compensation on"
    );
    let none_cfg = cfg.with_overrides(&["height_flow.gyro_compensation=false".into()])?;
    let off = Estimator::new(&none_cfg);
    ensure!(off.compensation() == Compensation::None);
    let gyro = Estimator::new(&cfg).with_compensation(Compensation::Gyro);
    let run = fly(profile, &cfg, seed, off, gyro);
    ensure!(run.shadow_matches_stack, "flow test: shadow ≠ stack stage");
    ensure!(run.end == End::Done, "flow test ended {:?}", run.end);
    Ok(run)
}

fn pts(recs: &[Rec], f: impl Fn(&Rec) -> f64) -> Vec<(f64, f64)> {
    recs.iter().map(|r| (r.t, f(r))).collect()
}

fn mm(x: f64) -> String {
    format!("{} mm", sig(x * 1e3, 2))
}

fn cms(x: f64) -> String {
    format!("{} m/s", sig(x, 2))
}

pub fn run(ctx: &Ctx) -> Result<Section> {
    let profile = flightctl::load_profile(&ctx.vehicle)?;
    let base = StackConfig::load_dir(&ctx.config_dir)?;
    let dir = ctx.out_dir.join("heightflow");
    std::fs::create_dir_all(&dir)?;
    let mut sec = Section::new("heightflow", "Phase 5 — height and flow");

    // ---- tilt-corrected height
    let tilt = tilt_run(&profile, &base, ctx.seed)?;
    let tm = tilt_metrics(&tilt.recs);
    // flying with the correction off (the stack's own height loop on the raw slant range)
    let raw_cfg = tilt_config(&base, false)?;
    let raw_flight = fly(
        &profile,
        &raw_cfg,
        ctx.seed,
        Estimator::new(&raw_cfg),
        Estimator::new(&raw_cfg),
    );
    let dip = |recs: &[Rec]| {
        recs.iter()
            .filter(|r| r.t > 2.0 && r.t < 9.0)
            .map(|r| r.h_true)
            .fold(f64::INFINITY, f64::min)
    };
    let (dip_on, dip_off) = (dip(&tilt.recs), dip(&raw_flight.recs));

    // ---- flow
    let flow = flow_run(&profile, &base, ctx.seed)?;
    let ft = flow_metrics(&flow.recs, TRANSLATION);
    let fr = flow_metrics(&flow.recs, ROTATION);

    println!("phase 5 — height and flow (plant truth, hall, hold {HOLD_H} m)");
    println!(
        "  tilt ±{TILT_DEG}° ({} samples ≥ {AT_TILT_DEG}°, max {:.1}°): height RMS error corrected {} vs raw {} (raw mean {}, geometry predicts {}); whole hover {} vs {}; vz RMS {}",
        tm.n_at_tilt,
        tm.max_tilt_deg,
        mm(tm.rms_corrected),
        mm(tm.rms_raw),
        mm(tm.mean_raw),
        mm(tm.predicted_raw),
        mm(tm.rms_corrected_all),
        mm(tm.rms_raw_all),
        cms(tm.rms_vz)
    );
    println!(
        "  lowest true height during the tilts: {} flying corrected, {} flying on the raw range",
        mm(dip_on),
        mm(dip_off)
    );
    println!("  velocity RMS error   none      gyro      attitude   (truth RMS, gyro rate RMS, attitude-estimate error RMS)");
    for (name, m) in [("translation", ft), ("rotation", fr)] {
        println!(
            "  {name:<12}         {:<9} {:<9} {:<10} ({}, {} rad/s, {:.1}°)",
            cms(m.none),
            cms(m.gyro),
            cms(m.attitude),
            cms(m.truth),
            sig(m.rate, 2),
            m.att_err_deg
        );
    }

    sec.row(
        "height test: hold height, tilt",
        "0.5 m, ±30° (by hand)",
        format!("{HOLD_H} m, max true tilt {:.1}°", tm.max_tilt_deg),
        "flown: commander attitude steps ±30° pitch then roll, 0.6 s each (hall)",
    );
    sec.row(
        &format!("height error at ≥ {AT_TILT_DEG}° tilt, corrected h = d·cosφ·cosθ"),
        "figure only (\"tracks the 0.5 m hold more accurately\")",
        format!("RMS {}", mm(tm.rms_corrected)),
        &format!(
            "{} samples at 100 Hz; estimator output vs true height",
            tm.n_at_tilt
        ),
    );
    sec.row(
        &format!("height error at ≥ {AT_TILT_DEG}° tilt, raw range"),
        "figure only",
        format!("RMS {} (mean {:+.0} mm)", mm(tm.rms_raw), tm.mean_raw * 1e3),
        &format!(
            "geometry h(1/cos − 1) predicts {:+.0} mm; {:.0}× the corrected error",
            tm.predicted_raw * 1e3,
            tm.rms_raw / tm.rms_corrected
        ),
    );
    sec.row(
        "sign of the uncorrected error",
        "reads lower (\"artificially decreases\")",
        format!(
            "reads {} ({:+.0} mm)",
            if tm.mean_raw > 0.0 { "higher" } else { "lower" },
            tm.mean_raw * 1e3
        ),
        if tm.mean_raw > 0.0 {
            "the slant range d = h/(cosφ cosθ) is longer than h: the write-up's sentence has the sign backwards"
        } else {
            "as the write-up says"
        },
    );
    sec.row(
        "flying on the raw range: lowest true height in the tilts",
        "(\"controller adds thrust\" runaway)",
        format!("{} (corrected: {})", mm(dip_off), mm(dip_on)),
        if dip_off < dip_on {
            "the height loop sees the vehicle too high and descends; no runaway"
        } else {
            "no deeper than with the correction"
        },
    );
    sec.row(
        "vertical velocity during the height test",
        "near zero in the hold",
        format!("RMS error {}", cms(tm.rms_vz)),
        "vs true vz over the whole hover incl. tilts",
    );
    sec.row(
        "height mix weight",
        "0.3",
        format!("{}", base.gains.height_flow.height_mix),
        "config height_flow.height_mix",
    );
    sec.row(
        "flow formula",
        "v_x = (flow_x − ω_y·dt)·h",
        "v_bx = (ω_y − σ₁)·Δ, Δ = h/(cosφ cosθ)".into(),
        "rates in rad/s (ω·dt is an angle, not a rate), sensor sign convention, slant distance",
    );
    sec.row(
        "velocity RMS error, scripted translation",
        "figure only",
        format!(
            "none {}, gyro {}, attitude {}",
            cms(ft.none),
            cms(ft.gyro),
            cms(ft.attitude)
        ),
        &format!(
            "±8° pairs forward/left and the position hold's return, true speed RMS {}",
            cms(ft.truth)
        ),
    );
    sec.row(
        "velocity RMS error, scripted rotation",
        "figure only (\"cleanly isolated\")",
        format!(
            "none {}, gyro {}, attitude {}",
            cms(fr.none),
            cms(fr.gyro),
            cms(fr.attitude)
        ),
        &format!(
            "±15° rocking every 0.2 s, gyro rate RMS {} rad/s; the gyro compensation cuts the error {:.0}×, the attitude-rate one {:.1}×",
            sig(fr.rate, 2),
            fr.none / fr.gyro,
            fr.none / fr.attitude
        ),
    );
    sec.row(
        "attitude-rate vs gyro compensation in maneuvers",
        "— (write-up uses the gyro)",
        format!(
            "{:.1}× the gyro's error in rotation, {:.1}× in translation",
            fr.attitude / fr.gyro,
            ft.attitude / ft.gyro
        ),
        "the complementary filter's correction term is a false rate in accelerated flight (see text): a finding for services/heightflow",
    );
    sec.row(
        "horizontal velocity mix weight",
        "0.7",
        format!("{}", base.gains.height_flow.flow_mix),
        "config height_flow.flow_mix (weight on the measurement, the framework's form)",
    );

    // ---- figures
    let tr = &tilt.recs;
    let tr: Vec<Rec> = tr
        .iter()
        .copied()
        .filter(|r| r.t > 1.5 && r.t < 9.5)
        .collect();
    let f_att = dir.join("tilt_attitude.png");
    plot::lines(
        &f_att,
        "Roll and pitch during the height test (±30°)",
        "time since hover start, s",
        "angle, deg",
        &[
            plot::Series {
                label: "roll estimate",
                points: &pts(&tr, |r| r.roll_est),
            },
            plot::Series {
                label: "pitch estimate",
                points: &pts(&tr, |r| r.pitch_est),
            },
            plot::Series {
                label: "roll truth",
                points: &pts(&tr, |r| r.roll_true),
            },
            plot::Series {
                label: "pitch truth",
                points: &pts(&tr, |r| r.pitch_true),
            },
        ],
    )?;
    let f_h = dir.join("tilt_height.png");
    plot::lines(
        &f_h,
        "Height: tilt-corrected estimate vs raw range (hold 0.5 m)",
        "time since hover start, s",
        "height, m",
        &[
            plot::Series {
                label: "raw range d",
                points: &pts(&tr, |r| r.range_raw),
            },
            plot::Series {
                label: "estimate, no correction",
                points: &pts(&tr, |r| r.off.height),
            },
            plot::Series {
                label: "estimate, d·cosφ·cosθ",
                points: &pts(&tr, |r| r.stack.height),
            },
            plot::Series {
                label: "truth",
                points: &pts(&tr, |r| r.h_true),
            },
        ],
    )?;
    let f_vz = dir.join("tilt_vz.png");
    plot::lines(
        &f_vz,
        "Vertical velocity during the height test",
        "time since hover start, s",
        "vz, m/s",
        &[
            plot::Series {
                label: "estimate",
                points: &pts(&tr, |r| r.stack.vz),
            },
            plot::Series {
                label: "truth",
                points: &pts(&tr, |r| r.vz_true),
            },
        ],
    )?;
    let rf = &raw_flight.recs;
    let rf: Vec<Rec> = rf
        .iter()
        .copied()
        .filter(|r| r.t > 1.5 && r.t < 9.5)
        .collect();
    let f_fly = dir.join("tilt_flying_raw.png");
    plot::lines(
        &f_fly,
        "True height: flying on the corrected vs the raw range",
        "time since hover start, s",
        "true height, m",
        &[
            plot::Series {
                label: "corrected (stack)",
                points: &pts(&tr, |r| r.h_true),
            },
            plot::Series {
                label: "raw range",
                points: &pts(&rf, |r| r.h_true),
            },
        ],
    )?;

    let fl: Vec<Rec> = flow
        .recs
        .iter()
        .copied()
        .filter(|r| r.t > 1.0 && r.t < 17.5)
        .collect();
    let f_rates = dir.join("flow_rates.png");
    plot::lines(
        &f_rates,
        "Roll and pitch rate (gyro) during the flow test",
        "time since hover start, s",
        "rate, rad/s",
        &[
            plot::Series {
                label: "roll rate ωx",
                points: &pts(&fl, |r| r.gyro_rates[0]),
            },
            plot::Series {
                label: "pitch rate ωy",
                points: &pts(&fl, |r| r.gyro_rates[1]),
            },
        ],
    )?;
    let fv: Vec<Rec> = fl.iter().copied().filter(|r| r.flow_valid).collect();
    let f_raw = dir.join("flow_raw.png");
    plot::lines(
        &f_raw,
        "Raw optical flow (translation, then rotation)",
        "time since hover start, s",
        "flow, rad/s",
        &[
            plot::Series {
                label: "σ1 (body x)",
                points: &pts(&fv, |r| r.flow[0]),
            },
            plot::Series {
                label: "σ2 (body y)",
                points: &pts(&fv, |r| r.flow[1]),
            },
        ],
    )?;
    let mut vfigs = Vec::new();
    for (axis, name) in [(0usize, "x"), (1, "y")] {
        let p = dir.join(format!("flow_v{name}.png"));
        plot::lines(
            &p,
            &format!("Body {name} velocity from flow vs truth"),
            "time since hover start, s",
            &format!("v_b{name}, m/s"),
            &[
                plot::Series {
                    label: "no compensation",
                    points: &pts(&fl, |r| r.off.v_body[axis]),
                },
                plot::Series {
                    label: "gyro compensation",
                    points: &pts(&fl, |r| r.gyro.v_body[axis]),
                },
                plot::Series {
                    label: "attitude-rate compensation (flown)",
                    points: &pts(&fl, |r| r.stack.v_body[axis]),
                },
                plot::Series {
                    label: "truth",
                    points: &pts(&fl, |r| r.v_true[axis]),
                },
            ],
        )?;
        vfigs.push(p);
    }

    // the sentences whose truth depends on the run, chosen by its numbers
    let sign_sentence = if tm.mean_raw > 0.0 {
        "The uncorrected height reads *higher*, not lower as the write-up says: the slant range \
         is longer than the height."
    } else {
        "The uncorrected height reads lower, as the write-up says."
    };
    let dip_sentence = if dip_off < dip_on {
        "the height loop, seeing the vehicle too high, descends; no thrust runaway."
    } else {
        "the height loop does not descend more than with the correction."
    };
    let verdict = if fr.attitude > fr.gyro && ft.attitude > ft.gyro {
        "In maneuvers the plain calibrated gyro is the better compensation, in both segments."
    } else if fr.attitude > fr.gyro || ft.attitude > ft.gyro {
        "In maneuvers the plain calibrated gyro is the better compensation in one segment only."
    } else {
        "In these maneuvers the attitude rate does no worse than the gyro."
    };
    sec.text = format!(
        "Both tests fly the stack in a hall (the profile's room enlarged; a held 30° tilt \
         accelerates at 5.7 m/s²) at the write-up's {HOLD_H} m, with scripted attitude steps of the \
         commander. The estimator variants run as shadows on exactly the attitude, range and flow \
         samples of the stack's height/flow stage (a shadow built like the stage matched it bit for \
         bit), so they are compared on identical data against the plant's truth.\n\n\
         **Tilt.** ±{TILT_DEG}° in pitch, then in roll, {TILT_HOLD_S} s each (the attitude estimator \
         integrates the gyro only here, as in phase 4: in accelerated flight the accelerometer \
         reads ≈ level and the complementary filter would pull a held tilt's estimate to 0°; the \
         write-up held the vehicle by hand, where it agrees with the tilt). At ≥ {AT_TILT_DEG}° of \
         true tilt the corrected estimate is off by {} RMS, the raw range by {} (mean {:+.0} mm; \
         h(1/cos − 1) predicts {:+.0} mm). {sign_sentence} Flying on the raw range, the lowest \
         true height during the tilts was {} against {} with the correction: {dip_sentence}\n\n\
         **Flow.** Translation: ±8° pairs, 0.5 s each (forward, stop, left, stop) and the \
         position hold's return, {:.0}–{:.0} s. Rotation: ±15° rocking every 0.2 s in pitch, then \
         roll, {:.0}–{:.1} s (gyro rate RMS {} rad/s). Velocity RMS error against the true \
         body-frame velocity, both axes: translation none {} / gyro {} / attitude-rate {}; \
         rotation none {} / gyro {} / attitude-rate {}. Without compensation the rotation reads as \
         ω·Δ of velocity; the write-up's gyro compensation removes it ({:.0}× smaller error in the \
         rotation segment).\n\n\
         **Attitude-rate against gyro compensation in maneuvers.** \
         `Compensation::Attitude` subtracts the rate of the attitude *estimate*, i.e. the gyro plus \
         the complementary filter's correction ρ/((1−ρ)dt)·(θ_acc − θ) ≈ 5 s⁻¹·(θ_acc − θ). In \
         accelerated flight the accelerometer reads ≈ level, so while the vehicle is tilted that \
         term is a false rotation of ≈ 5 s⁻¹ × the tilt, which becomes velocity error: {} vs the \
         gyro's {} in rotation, {} vs {} in translation (the attitude estimate itself is off by {:.1}° \
         / {:.1}° RMS in those segments, for the same reason). It removes a gyro bias from the \
         velocity in steady hover (services/heightflow unit tests), where θ_acc ≈ θ. {verdict} The \
         stack's default is the gyro (`height_flow.flow_rotation = \"gyro\"`). The flow flight \
         here flies the attitude-rate variant so that both are measured on the same data.\n",
        mm(tm.rms_corrected),
        mm(tm.rms_raw),
        tm.mean_raw * 1e3,
        tm.predicted_raw * 1e3,
        mm(dip_off),
        mm(dip_on),
        TRANSLATION.0,
        TRANSLATION.1,
        ROTATION.0,
        ROTATION.1,
        sig(fr.rate, 2),
        cms(ft.none),
        cms(ft.gyro),
        cms(ft.attitude),
        cms(fr.none),
        cms(fr.gyro),
        cms(fr.attitude),
        fr.none / fr.gyro,
        cms(fr.attitude),
        cms(fr.gyro),
        cms(ft.attitude),
        cms(ft.gyro),
        fr.att_err_deg,
        ft.att_err_deg,
    );
    let rel = |p: &std::path::Path| {
        p.strip_prefix(&ctx.out_dir)
            .map(|x| x.to_path_buf())
            .unwrap_or_else(|_| p.to_path_buf())
    };
    for p in [&f_att, &f_h, &f_vz, &f_fly, &f_rates, &f_raw]
        .into_iter()
        .chain(vfigs.iter())
    {
        sec.figures.push(rel(p));
    }
    Ok(sec)
}
