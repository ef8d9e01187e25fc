//! Phase 1 — IMU characterization: per-axis mean and σ of gyro and accelerometer with motors off
//! and at a steady command (motor stand at the hover PWM of the stack's vehicle.toml), the on/off
//! σ ratio, scripted rotations that verify the axis signs, and noise on/off.
//!
//! Only sensor samples are used for the statistics; the plant's truth is used only where the
//! write-up compared against known motion (the sign checks).

use crate::plot::{self, Series};
use crate::report::Section;
use crate::{mean_std, sig, Ctx};
use anyhow::Result;
use ipc_types::{RawImu, G0, TICK_S};
use plant::{Plant, PlantOptions, Profile, Rig};
use quad_config::StackConfig;

/// Gyro (rad/s) and accelerometer (m/s²) of a raw sample, sensor axes, SI units.
pub fn si(raw: &RawImu) -> ([f64; 3], [f64; 3]) {
    (
        raw.gyro_dps.map(f64::to_radians),
        raw.accel_g.map(|a| a * G0),
    )
}

/// Per-axis statistics of a still recording.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct ImuStats {
    pub gyro_mean: [f64; 3],
    pub gyro_sigma: [f64; 3],
    pub accel_mean: [f64; 3],
    pub accel_sigma: [f64; 3],
}

/// Samples of a recording: time, gyro, accel.
pub type Samples = Vec<(f64, [f64; 3], [f64; 3])>;

pub fn stats(s: &Samples) -> ImuStats {
    let mut st = ImuStats::default();
    for i in 0..3 {
        let g: Vec<f64> = s.iter().map(|x| x.1[i]).collect();
        let a: Vec<f64> = s.iter().map(|x| x.2[i]).collect();
        (st.gyro_mean[i], st.gyro_sigma[i]) = mean_std(&g);
        (st.accel_mean[i], st.accel_sigma[i]) = mean_std(&a);
    }
    st
}

/// Hover rotor speed and PWM as the stack knows them (vehicle.toml).
pub fn hover_command(cfg: &StackConfig) -> (f64, f64) {
    let v = &cfg.vehicle;
    let omega = (v.mass * v.gravity / (4.0 * v.kappa)).sqrt();
    (omega, v.pwm_offset + v.pwm_slope * omega)
}

/// Records the IMU on a rig at a constant PWM on all motors: `settle_s` discarded, then `secs`.
pub fn record_still(
    profile: &Profile,
    opts: PlantOptions,
    pwm: f64,
    settle_s: f64,
    secs: f64,
) -> Samples {
    let mut p = Plant::new(profile.clone(), opts);
    let cmd = [pwm; 4];
    let n_settle = (settle_s / TICK_S).round() as usize;
    let n = (secs / TICK_S).round() as usize;
    for _ in 0..n_settle {
        p.step(&cmd);
    }
    let mut out = Vec::with_capacity(n);
    for k in 0..n {
        let f = p.step(&cmd);
        let (g, a) = si(&f.imu);
        out.push((k as f64 * TICK_S, g, a));
    }
    out
}

/// One scripted rotation: torque doublet about `axis` in free flight (motors at hover, no
/// controller). Returns (time, gyro, accel, true body rates).
pub fn doublet(
    profile: &Profile,
    cfg: &StackConfig,
    seed: u64,
    axis: usize,
) -> Vec<(f64, [f64; 3], [f64; 3], [f64; 3])> {
    let (om, pwm0) = hover_command(cfg);
    let mut p = Plant::new(
        profile.clone(),
        PlantOptions {
            seed,
            noise: true,
            rig: Rig::Free,
        },
    );
    p.place([0.0, 0.0, 1.2], [0.0; 3], [0.0; 3], [om; 4]);
    // per-rotor signs of a positive torque about x, y, z (rotor layout of the reference)
    const SIGNS: [[f64; 4]; 3] = [
        [1.0, -1.0, -1.0, 1.0],
        [-1.0, -1.0, 1.0, 1.0],
        [1.0, -1.0, 1.0, -1.0],
    ];
    let dpwm = if axis == 2 { 10.0 } else { 1.5 };
    // settle 0.2 s, +0.15 s, −0.3 s, +0.15 s, coast 0.2 s
    let phases = [
        (0.2, 0.0),
        (0.15, 1.0),
        (0.3, -1.0),
        (0.15, 1.0),
        (0.2, 0.0),
    ];
    let mut out = Vec::new();
    let mut t = 0.0;
    for (dur, s) in phases {
        let cmd: [f64; 4] = std::array::from_fn(|r| pwm0 + s * dpwm * SIGNS[axis][r]);
        for _ in 0..(dur / TICK_S).round() as usize {
            let f = p.step(&cmd);
            let (g, a) = si(&f.imu);
            out.push((t, g, a, f.truth.body_rates));
            t += TICK_S;
        }
    }
    out
}

/// Slope (through the origin) and correlation of `y` against `x`.
pub fn slope_corr(x: &[f64], y: &[f64]) -> (f64, f64) {
    let sxy: f64 = x.iter().zip(y).map(|(a, b)| a * b).sum();
    let sxx: f64 = x.iter().map(|a| a * a).sum();
    let syy: f64 = y.iter().map(|a| a * a).sum();
    (sxy / sxx, sxy / (sxx * syy).sqrt())
}

fn axis_series(s: &Samples, gyro: bool, scale: f64) -> [Vec<(f64, f64)>; 3] {
    std::array::from_fn(|i| {
        s.iter()
            .map(|x| (x.0, scale * if gyro { x.1[i] } else { x.2[i] }))
            .collect()
    })
}

fn plot3(path: &std::path::Path, title: &str, y: &str, d: &[Vec<(f64, f64)>; 3]) -> Result<()> {
    plot::lines(
        path,
        title,
        "time [s]",
        y,
        &[
            Series {
                label: "x",
                points: &d[0],
            },
            Series {
                label: "y",
                points: &d[1],
            },
            Series {
                label: "z",
                points: &d[2],
            },
        ],
    )
}

pub fn run(ctx: &Ctx) -> Result<Section> {
    let profile = crate::world(ctx)?;
    let cfg = crate::stack_config(ctx)?;
    let secs = if ctx.quick { 2.0 } else { 10.0 };
    let (om_h, pwm_h) = hover_command(&cfg);
    let opts = |noise: bool, rig: Rig| PlantOptions {
        seed: ctx.seed,
        noise,
        rig,
    };

    // motors off: resting on the floor; motors on: on the motor stand at the hover command
    let off = record_still(&profile, opts(true, Rig::Free), 0.0, 0.2, secs);
    let on = record_still(&profile, opts(true, Rig::Stand), pwm_h, 1.0, secs);
    let (s_off, s_on) = (stats(&off), stats(&on));
    let ratio: [f64; 3] = std::array::from_fn(|i| s_on.gyro_sigma[i] / s_off.gyro_sigma[i]);
    let off_q = stats(&record_still(
        &profile,
        opts(false, Rig::Free),
        0.0,
        0.2,
        secs.min(2.0),
    ));
    let on_q = stats(&record_still(
        &profile,
        opts(false, Rig::Stand),
        pwm_h,
        1.0,
        secs.min(2.0),
    ));
    let quiet_max = off_q
        .gyro_sigma
        .iter()
        .chain(&on_q.gyro_sigma)
        .chain(&off_q.accel_sigma)
        .chain(&on_q.accel_sigma)
        .fold(0.0f64, |m, v| m.max(*v));

    // scripted rotations: gyro against the true body rate, per axis
    let mut rot_g: [Vec<(f64, f64)>; 3] = Default::default();
    let mut rot_a: [Vec<(f64, f64)>; 3] = Default::default();
    let mut rot_rows = Vec::new();
    let mut t0 = 0.0;
    for axis in 0..3 {
        let d = doublet(&profile, &cfg, ctx.seed + 10 + axis as u64, axis);
        let truth: Vec<f64> = d.iter().map(|x| x.3[axis]).collect();
        let meas: Vec<f64> = d.iter().map(|x| x.1[axis]).collect();
        let (slope, corr) = slope_corr(&truth, &meas);
        let (i_pk, peak) = meas.iter().enumerate().fold((0, 0.0f64), |b, (i, v)| {
            if v.abs() > b.1.abs() {
                (i, *v)
            } else {
                b
            }
        });
        let _ = i_pk;
        for x in &d {
            for i in 0..3 {
                rot_g[i].push((t0 + x.0, x.1[i].to_degrees()));
                rot_a[i].push((t0 + x.0, x.2[i]));
            }
        }
        t0 += d.last().map(|x| x.0).unwrap_or(0.0) + TICK_S;
        rot_rows.push((axis, slope, corr, peak));
    }
    let acc_z_mean = mean_std(&rot_a[2].iter().map(|p| p.1).collect::<Vec<_>>()).0;

    // static tilts on the stand: the accelerometer sees gravity where the axis convention says
    let tilt = 20f64.to_radians();
    let mut tilt_ok = Vec::new();
    for (k, euler) in [[tilt, 0.0, 0.0], [0.0, tilt, 0.0]].iter().enumerate() {
        let mut p = Plant::new(profile.clone(), opts(true, Rig::Stand));
        p.place([0.0, 0.0, 1.0], [0.0; 3], *euler, [0.0; 4]);
        let mut acc = [0.0; 3];
        let n = 500;
        for _ in 0..n {
            let f = p.step(&[0.0; 4]);
            let (_, a) = si(&f.imu);
            for i in 0..3 {
                acc[i] += a[i] / n as f64;
            }
        }
        let ang = attitude::accel_angles(&acc);
        tilt_ok.push((k, ang[k].to_degrees()));
    }

    // figures
    let out = &ctx.out_dir;
    let figs = [
        "imu_gyro_off.png",
        "imu_gyro_on.png",
        "imu_rotation_gyro.png",
        "imu_rotation_accel.png",
    ];
    plot3(
        &out.join(figs[0]),
        "Gyroscope, motors off (resting)",
        "rate [rad/s]",
        &axis_series(&off, true, 1.0),
    )?;
    plot3(
        &out.join(figs[1]),
        &format!("Gyroscope, motors on (stand, PWM {pwm_h:.0})"),
        "rate [rad/s]",
        &axis_series(&on, true, 1.0),
    )?;
    plot3(
        &out.join(figs[2]),
        "Gyroscope during scripted rotations (x, then y, then z doublet)",
        "rate [deg/s]",
        &rot_g,
    )?;
    plot3(
        &out.join(figs[3]),
        "Accelerometer during the same rotations",
        "specific force [m/s²]",
        &rot_a,
    )?;

    // table
    let mut s = Section::new("imu", "Phase 1 — IMU characterization");
    let f3 =
        |v: [f64; 3], d: usize| format!("{} / {} / {}", sig(v[0], d), sig(v[1], d), sig(v[2], d));
    s.row(
        "gyro σ motors off x/y/z [rad/s]",
        "0.0010",
        f3(s_off.gyro_sigma, 2),
        "resting on the floor",
    );
    s.row(
        "gyro σ motors on x/y/z [rad/s]",
        "0.0235 (x), 0.0054 (z)",
        f3(s_on.gyro_sigma, 3),
        &format!("motor stand at the stack's hover PWM {pwm_h:.1} (Ω {om_h:.0} rad/s)"),
    );
    s.row(
        "gyro σ ratio on/off x/y/z",
        "~23× (x, y)",
        f3(ratio, 3),
        "vibration, z less affected",
    );
    s.row(
        "gyro mean motors on x/y/z [rad/s]",
        "close to 0",
        f3(s_on.gyro_mean, 2),
        "the turn-on bias (no vibration offset): calibrated from a still window",
    );
    s.row(
        "gyro mean on − off x/y/z [rad/s]",
        "≈ 0 (no vibration bias)",
        f3(
            std::array::from_fn(|i| s_on.gyro_mean[i] - s_off.gyro_mean[i]),
            2,
        ),
        "vibration is zero-mean: a stationary snapshot calibrates the bias",
    );
    s.row(
        "accel σ motors off x/y/z [m/s²]",
        "—",
        f3(s_off.accel_sigma, 3),
        "",
    );
    s.row(
        "accel σ motors on x/y/z [m/s²]",
        "—",
        f3(s_on.accel_sigma, 3),
        "",
    );
    s.row(
        "accel z at rest [m/s²]",
        "9.8196",
        sig(s_off.accel_mean[2], 5),
        "g plus the z bias",
    );
    s.row(
        "accel z mean during rotations [m/s²]",
        "up to 9.8196 (hand-held)",
        sig(acc_z_mean, 5),
        "ours in free flight: the accelerometer reads thrust/mass, not gravity",
    );
    for (axis, slope, corr, peak) in &rot_rows {
        let name = ["x", "y", "z"][*axis];
        s.row(
            &format!("rotation about {name}: gyro/true rate slope, corr"),
            "signs verified by hand",
            format!("{} , {}", sig(*slope, 4), sig(*corr, 4)),
            &format!(
                "peak {} deg/s (write-up: −6.982 deg/s about y)",
                sig(peak.to_degrees(), 4)
            ),
        );
    }
    for (k, deg) in &tilt_ok {
        s.row(
            &format!("+20° static {} → accel angle", ["roll", "pitch"][*k]),
            "—",
            format!("{} °", sig(*deg, 4)),
            "sign and size of the gravity direction",
        );
    }
    s.row(
        "σ of every channel, noise off",
        "zero",
        format!("{quiet_max:.1e}"),
        "noise switch (float rounding only)",
    );
    s.text = format!(
        "Motors off: {secs} s resting on the floor. Motors on: {secs} s on the motor stand at the \
         hover command of the stack's vehicle.toml (PWM {pwm_h:.1}), after 1 s of spin-up. Gyro in \
         rad/s, accelerometer in m/s², sensor axes. Rotations: open-loop torque doublets in free \
         flight (no controller), the gyro compared with the plant's true body rate; a slope of 1 \
         and correlation near 1 confirm sign and scale on every axis. With noise off every \
         channel's σ is {quiet_max:.1e}: the plant's noise is synthetic, as in the write-up.\n"
    );
    s.figures = figs.iter().map(|f| f.into()).collect();

    // the checks' outcome, as measured; a wrong sign is an error of the chain and fails the command
    let off: Vec<String> = rot_rows
        .iter()
        .filter(|(_, slope, corr, _)| !(*slope > 0.9 && *slope < 1.1 && *corr > 0.9))
        .map(|(axis, slope, corr, _)| {
            format!(
                "{} (slope {}, corr {})",
                ["x", "y", "z"][*axis],
                sig(*slope, 3),
                sig(*corr, 3)
            )
        })
        .collect();
    s.text += &if off.is_empty() {
        "On every axis the slope lies within 10 % of 1 with a correlation above 0.9: sign and \
         scale confirmed.\n"
            .to_string()
    } else {
        format!(
            "The sign holds on every axis, but on {} the slope or the correlation is outside the \
             check's bounds (slope 0.9-1.1, correlation above 0.9) on this plant.\n",
            off.join(", ")
        )
    };
    if let Some((axis, slope, ..)) = rot_rows.iter().find(|(_, slope, ..)| *slope <= 0.0) {
        anyhow::bail!("imu: axis {axis} reads the rotation with the wrong sign (slope {slope})");
    }
    Ok(s)
}
