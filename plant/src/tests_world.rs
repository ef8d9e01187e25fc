//! Statistics of the world's disturbances, imperfections and sensor faults, measured on the
//! plant's own output (the models' own unit tests sit beside them: air, battery, spread, floor).

use crate::faults::{Sensor, Silence};
use crate::profile::GRAVITY;
use crate::*;
use ipc_types::*;

fn indoor() -> Profile {
    Profile::named("indoor").unwrap()
}

fn free(profile: Profile, seed: u64, noise: bool) -> Plant {
    Plant::new(
        profile,
        PlantOptions {
            seed,
            noise,
            rig: Rig::Free,
        },
    )
}

/// A profile with every random process of the sensors and rotors off (σ = 0), so that one
/// imperfection can be measured alone with `noise` on.
fn quiet(mut p: Profile) -> Profile {
    p.motor.speed_noise = 0.0;
    p.imu.gyro_sigma_off = 0.0;
    p.imu.gyro_sigma_hover = [0.0; 3];
    p.imu.accel_sigma_off = 0.0;
    p.imu.accel_sigma_hover = [0.0; 3];
    p.imu.gyro_bias_sigma = 0.0;
    p.imu.gyro_bias_walk = 0.0;
    p.imu.accel_bias = [0.0; 3];
    p.range.sigma_near = 0.0;
    p.range.sigma_far = 0.0;
    p.flow.noise_counts = 0.0;
    p.rig.tacho_sigma = 0.0;
    p.air = Default::default();
    p.spread = Default::default();
    p
}

fn std_dev(x: &[f64]) -> f64 {
    let m = x.iter().sum::<f64>() / x.len() as f64;
    (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / x.len() as f64).sqrt()
}

#[test]
fn every_built_in_profile_parses_and_checks() {
    for name in Profile::BUILT_IN {
        Profile::named(name).unwrap_or_else(|e| panic!("{name}: {e:#}"));
    }
}

#[test]
fn steady_wind_pushes_through_the_rotor_drag() {
    let mut p = quiet(Profile::course());
    p.air.wind = [1.0, 0.0, 0.0];
    let mut pl = free(p.clone(), 1, true);
    let om = pl.hover_omega();
    let pwm = pl.true_pwm_for(om);
    pl.place([0.0, 0.0, 1.0], [0.0; 3], [0.0; 3], [om; 4]);
    let f = *pl.step(&[pwm; 4]);
    // F = K·ΣΩ·(w − v) at v = 0: a = K_xy·4Ω·w/m along the wind
    let a = p.aero.drag[0] * 4.0 * om * 1.0 / p.body.mass;
    let want = a * TICK_S;
    let vx = f.truth.velocity[0];
    assert!((vx / want - 1.0).abs() < 1e-3, "{vx} vs {want}");
    assert_eq!(pl.wind(), [1.0, 0.0, 0.0]);
    // still air: no push at all
    let mut still = free(quiet(Profile::course()), 1, true);
    still.place([0.0, 0.0, 1.0], [0.0; 3], [0.0; 3], [om; 4]);
    assert_eq!(still.step(&[pwm; 4]).truth.velocity[0], 0.0);
}

#[test]
fn turbulence_reaches_the_vehicle_with_its_sigma() {
    let mut p = quiet(Profile::course());
    p.air.turbulence_sigma = 0.2;
    let mut pl = free(p, 4, true);
    let om = pl.hover_omega();
    let pwm = pl.true_pwm_for(om);
    pl.place([0.0, 0.0, 1.0], [0.0; 3], [0.0; 3], [om; 4]);
    // 1800 s of the air the plant uses (~300 of its slowest time scales, L/V = 3 m / 0.5 m/s)
    let mut u = Vec::new();
    for _ in 0..900_000 {
        pl.step(&[pwm; 4]);
        u.push(pl.wind()[1]);
        if pl.tick() % 500 == 0 {
            pl.place([0.0, 0.0, 1.0], [0.0; 3], [0.0; 3], [om; 4]);
        }
    }
    let s = std_dev(&u);
    assert!((s / 0.2 - 1.0).abs() < 0.12, "σ_v {s}");
}

#[test]
fn centre_of_mass_offset_torque_is_thrust_times_lever() {
    let mut p = quiet(Profile::course());
    p.body.com_offset = [0.0, -0.003, 0.0]; // 3 mm to the right
    let mut pl = free(p.clone(), 1, true);
    let om = pl.hover_omega();
    let pwm = pl.true_pwm_for(om);
    pl.place([0.0, 0.0, 1.0], [0.0; 3], [0.0; 3], [om; 4]);
    let f = *pl.step(&[pwm; 4]);
    let thrust = 4.0 * p.motor.kappa * om * om;
    let alpha = 0.003 * thrust / p.body.inertia[0][0];
    let wx = f.truth.body_rates[0];
    assert!((wx / (alpha * TICK_S) - 1.0).abs() < 1e-3, "{wx}");
    assert!(f.truth.body_rates[1].abs() < 1e-12);
    // without noise the vehicle is ideal: no offset
    let mut ideal = free(p, 1, false);
    ideal.place([0.0, 0.0, 1.0], [0.0; 3], [0.0; 3], [om; 4]);
    assert_eq!(ideal.step(&[pwm; 4]).truth.body_rates[0], 0.0);
}

#[test]
fn motor_spread_gives_each_rotor_its_own_kappa_and_lag() {
    let mut p = quiet(Profile::course());
    p.spread.kappa_sigma = 0.03;
    p.spread.tau_sigma = 0.15;
    let pl = free(p.clone(), 3, true);
    let v = pl.imperfections();
    assert!(v.kappa.windows(2).any(|w| w[0] != w[1]));
    assert!(v.tau.windows(2).any(|w| w[0] != w[1]));
    // a stand step shows each rotor's own lag
    let mut st = Plant::new(
        p,
        PlantOptions {
            seed: 3,
            noise: true,
            rig: Rig::Stand,
        },
    );
    let (w0, w1) = (1000.0, 1800.0);
    st.place([0.0, 0.0, 1.0], [0.0; 3], [0.0; 3], [w0; 4]);
    let pwm = st.true_pwm_for(w1);
    let n = 15; // 30 ms
    let mut f = *st.frame();
    for _ in 0..n {
        f = *st.step(&[pwm; 4]);
    }
    let tau = st.imperfections().tau;
    for r in 0..4 {
        let frac = (f.truth.rotor_speed[r] - w0) / (w1 - w0);
        let want = 1.0 - (-(n as f64 * TICK_S) / tau[r][0]).exp();
        assert!((frac - want).abs() < 1e-9, "rotor {r}: {frac} vs {want}");
    }
}

/// Amplitude of the tone at `hz` in a 500 Hz series (Goertzel / DFT at one frequency).
fn tone(x: &[f64], hz: f64) -> f64 {
    let w = std::f64::consts::TAU * hz * TICK_S;
    let (mut re, mut im) = (0.0, 0.0);
    for (k, v) in x.iter().enumerate() {
        re += v * (w * k as f64).cos();
        im += v * (w * k as f64).sin();
    }
    2.0 * (re * re + im * im).sqrt() / x.len() as f64
}

#[test]
fn a_propeller_imbalance_is_a_tone_at_its_rotors_speed() {
    let mut p = quiet(Profile::course());
    p.motor.imbalance_gyro = [0.02, 0.0, 0.0, 0.0];
    p.motor.imbalance_accel = [0.4, 0.0, 0.0, 0.0];
    p.imu.vibration_tonal_share = 0.0;
    let stand = |p: Profile| {
        Plant::new(
            p,
            PlantOptions {
                seed: 2,
                noise: true,
                rig: Rig::Stand,
            },
        )
    };
    // rotor 1 at 1100 rad/s (175 Hz), the others at hover speed
    let speeds = [1100.0, 1428.0, 1428.0, 1428.0];
    let mut pl = stand(p.clone());
    let pwm: [f64; 4] = std::array::from_fn(|i| pl.true_pwm_for(speeds[i]));
    pl.place([0.0, 0.0, 1.0], [0.0; 3], [0.0; 3], speeds);
    let f: Vec<Frame> = (0..20_000).map(|_| *pl.step(&pwm)).collect();
    let gx: Vec<f64> = f.iter().map(|x| x.imu.gyro_dps[0].to_radians()).collect();
    let ay: Vec<f64> = f.iter().map(|x| x.imu.accel_g[1] * G0).collect();
    let hz = 1100.0 / std::f64::consts::TAU;
    // the 500 Hz sample is the mean of two 1 kHz samples: the tone is scaled by cos(π f / 1 kHz)
    let mean2 = (std::f64::consts::PI * hz / 1000.0).cos();
    let s = (1100.0f64 / 1428.0).powi(2);
    let g = tone(&gx, hz);
    assert!((g / (0.02 * s * mean2) - 1.0).abs() < 0.05, "gyro tone {g}");
    let a = tone(&ay, hz);
    assert!((a / (0.4 * s * mean2) - 1.0).abs() < 0.05, "accel tone {a}");
    assert!(tone(&gx, 190.0) < 0.05 * g, "no tone elsewhere");
    // a balanced rotor set: no tone
    let mut pl = stand(quiet(Profile::course()));
    pl.place([0.0, 0.0, 1.0], [0.0; 3], [0.0; 3], speeds);
    let f: Vec<f64> = (0..20_000)
        .map(|_| pl.step(&pwm).imu.gyro_dps[0].to_radians())
        .collect();
    assert!(tone(&f, hz) < 1e-9);
}

#[test]
fn imu_misalignment_and_scale_rotate_and_scale_what_it_reads() {
    let mut p = quiet(Profile::course());
    p.imu.misalignment_deg = [0.0, 2.0, 0.0];
    p.imu.accel_scale = [1.0, 1.0, 1.02];
    let mut pl = free(p, 1, true);
    let f = *pl.step(&[0.0; 4]);
    // at rest the specific force is g along body z; the sensor sees it rotated by 2° about y
    let a: Vec<f64> = f.imu.accel_g.iter().map(|x| x * G0).collect();
    let th = 2f64.to_radians();
    assert!((a[0] - GRAVITY * th.sin()).abs() < 1e-9, "{a:?}");
    assert!((a[2] - 1.02 * GRAVITY * th.cos()).abs() < 1e-9, "{a:?}");
}

#[test]
fn the_battery_sags_under_load_and_the_thrust_per_pwm_falls() {
    let mut p = indoor();
    p.battery.initial_soc = 0.04;
    // a fast first-order motor, so that the rotor follows the sagging supply within 1e-3
    (p.motor.tau_up, p.motor.tau_down) = (0.03, 0.03);
    p.motor.lag_quadratic = [0.0; 2];
    let mut pl = free(p.clone(), 1, false);
    let v_idle = pl.battery_volts();
    let om = pl.hover_omega();
    // the PWM that holds hover at the nominal voltage
    let pwm = pl.true_pwm_for(om);
    pl.place([0.0, 0.0, 1.0], [0.0; 3], [0.0; 3], [om; 4]);
    let mut first = None;
    for _ in 0..250 {
        pl.step(&[pwm; 4]);
        pl.place(
            [0.0, 0.0, 1.0],
            [0.0; 3],
            [0.0; 3],
            pl.frame().truth.rotor_speed,
        );
        first.get_or_insert(pl.frame().battery);
    }
    let v_load = pl.battery_volts();
    let om_load = pl.frame().truth.rotor_speed[0];
    assert!(v_load < v_idle - 0.2, "sag {v_idle} -> {v_load}");
    // the rotor follows the map at PWM·V/V_nominal
    let want = p.omega_from_pwm(pwm * v_load / p.battery.nominal_v);
    assert!((om_load / want - 1.0).abs() < 1e-3, "{om_load} vs {want}");
    assert!(om_load < om);
    // the battery's sensor reports it every 5th tick
    let b = pl
        .frame()
        .battery
        .or(first.unwrap())
        .expect("a battery sample");
    assert_eq!(b.status, battery_status::VALID);
    // flat: the voltage collapses below the firmware's critical 3.0 V
    for _ in 0..(60.0 / TICK_S) as usize {
        pl.step(&[pwm; 4]);
        pl.place(
            [0.0, 0.0, 1.0],
            [0.0; 3],
            [0.0; 3],
            pl.frame().truth.rotor_speed,
        );
    }
    assert!(
        pl.battery_soc() < 0.0 && pl.battery_volts() < 3.0,
        "{}",
        pl.battery_volts()
    );
}

#[test]
fn range_sigma_follows_the_vl53l1x_model_and_outliers_come_at_their_rate() {
    let mut p = quiet(indoor());
    p.range.sigma_near = 0.0025;
    p.range.sigma_far = 0.2;
    p.range.outlier_rate = 0.05;
    let mut pl = free(p.clone(), 6, true);
    let om = pl.hover_omega();
    // tilted 60° at 1.6 m: the sensor looks 3.2 m along its axis
    let (h, tilt) = (1.6, 60f64.to_radians());
    let d = h / tilt.cos();
    let (mut good, mut outliers, mut n) = (Vec::new(), 0, 0);
    while n < 4000 {
        pl.place([0.0, 0.0, h], [0.0; 3], [tilt, 0.0, 0.0], [om; 4]);
        for _ in 0..10 {
            pl.step(&[0.0; 4]);
        }
        // the sample of this tick was taken at the placed attitude (one tick of free fall)
        let f = pl.frame();
        if let Some(r) = f.range {
            n += 1;
            if r.distance_m >= 5.0 {
                outliers += 1;
                assert_eq!(r.status, range_status::VALID, "an outlier looks valid");
            } else {
                let up = {
                    let q = f.truth.quaternion;
                    1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2])
                };
                good.push(r.distance_m - f.truth.position[2] / up);
            }
        }
    }
    let k = (0.2f64 / 0.0025 - 1.0).ln() / (p.range.max_m - p.range.near_m);
    let want = 0.0025 * (1.0 + (k * (d - p.range.near_m)).exp());
    let s = std_dev(&good);
    assert!((s / want - 1.0).abs() < 0.08, "σ({d:.2} m) {s} vs {want}");
    let rate = outliers as f64 / n as f64;
    assert!((rate - 0.05).abs() < 0.012, "outlier rate {rate}");
}

/// Flow samples of a plant hovering still at (x, y), 0.5 m up, for `n` samples.
fn still_flow(p: &Profile, seed: u64, x: f64, y: f64, n: usize) -> Vec<Flow> {
    let mut pl = free(p.clone(), seed, true);
    let om = pl.hover_omega();
    let mut out = Vec::new();
    while out.len() < n {
        pl.place([x, y, 0.5], [0.0; 3], [0.0; 3], [om; 4]);
        // held in place: every flow window sees a still vehicle
        for _ in 0..5 {
            pl.step(&[0.0; 4]);
            pl.place([x, y, 0.5], [0.0; 3], [0.0; 3], [om; 4]);
        }
        if let Some(f) = pl.frame().flow {
            out.push(f);
        }
    }
    out
}

#[test]
fn flow_quality_and_noise_follow_the_floor_texture() {
    let mut p = quiet(indoor());
    p.flow.dropout_rate = 0.0;
    p.flow.outlier_rate = 0.0;
    let fit = p.flow.noise_fit.unwrap();
    let sig = |squal: f64| fit[0] + fit[1] * squal;
    // the indoor floor: rich (9) at the start, a plainer mat (6) at (0.6, 0.3), a worn patch
    // (3) at (−0.5, 1.0), a featureless tile (0) at (0.8, 0.6)
    for (x, y, digit) in [(0.1, 0.1, 9.0), (0.6, 0.3, 6.0), (-0.5, 1.0, 3.0)] {
        let f = still_flow(&p, 2, x, y, 3000);
        let squal = (p.flow.squal_max * digit / 9.0).round();
        assert!(
            f.iter().all(|s| s.valid == 1 && s.squal as f64 == squal),
            "{digit}"
        );
        let c: Vec<f64> = f.iter().map(|s| s.counts[0] as f64).collect();
        let got = std_dev(&c);
        // rounding the Gaussian to counts adds ~1/12 count² of variance
        let want = (sig(squal).powi(2) + 1.0 / 12.0).sqrt();
        assert!(
            (got / want - 1.0).abs() < 0.08,
            "texture {digit}: σ {got} vs {want}"
        );
    }
    let hole = still_flow(&p, 2, 0.8, 0.6, 200);
    assert!(hole
        .iter()
        .all(|s| s.valid == 0 && s.squal == 0 && s.counts == [0, 0]));
}

#[test]
fn flow_dropouts_and_outliers_come_at_their_rates() {
    let mut p = quiet(indoor());
    p.flow.dropout_rate = 0.05;
    p.flow.outlier_rate = 0.05;
    let f = still_flow(&p, 8, 0.1, 0.1, 6000);
    let drops = f.iter().filter(|s| s.valid == 0 && s.squal == 0).count() as f64;
    let outs: Vec<&Flow> = f
        .iter()
        .filter(|s| s.counts.iter().any(|c| c.abs() >= 100))
        .collect();
    let n = f.len() as f64;
    assert!((drops / n - 0.05).abs() < 0.01, "dropouts {}", drops / n);
    // outliers only among the samples that tracked
    let rate = outs.len() as f64 / (n - drops);
    assert!((rate - 0.05).abs() < 0.01, "outliers {rate}");
    assert!(outs
        .iter()
        .all(|s| s.counts.iter().all(|c| c.abs() <= 200 + 20)));
    let pos = outs
        .iter()
        .filter(|s| s.counts[0] + s.counts[1] > 0)
        .count() as f64;
    assert!((pos / outs.len() as f64 - 0.5).abs() < 0.12, "both signs");
    let x_axis = outs.iter().filter(|s| s.counts[0].abs() >= 100).count() as f64;
    assert!((x_axis / outs.len() as f64 - 0.5).abs() < 0.12, "both axes");
}

#[test]
fn a_silent_window_sends_samples_that_carry_nothing() {
    let mut p = quiet(indoor());
    p.faults.silent = vec![
        Silence {
            sensor: Sensor::Range,
            from_s: 0.1,
            for_s: 0.2,
        },
        Silence {
            sensor: Sensor::Flow,
            from_s: 0.1,
            for_s: 0.2,
        },
        Silence {
            sensor: Sensor::Battery,
            from_s: 0.1,
            for_s: 0.2,
        },
    ];
    p.range.outlier_rate = 0.0;
    p.flow.dropout_rate = 0.0;
    let mut pl = free(p, 1, true);
    let om = pl.hover_omega();
    let pwm = pl.true_pwm_for(om);
    pl.place([0.1, 0.1, 0.5], [0.0; 3], [0.0; 3], [om; 4]);
    let (mut silent, mut heard) = (0, 0);
    for _ in 0..250 {
        let f = *pl.step(&[pwm; 4]);
        let t = f.truth.header.tick;
        let inside = (50..150).contains(&t);
        if let Some(r) = f.range {
            assert_eq!(r.status == range_status::NO_DATA, inside, "range at {t}");
        }
        if let Some(fl) = f.flow {
            assert_eq!(fl.valid == 0, inside, "flow at {t}");
        }
        if let Some(b) = f.battery {
            assert_eq!(
                b.status == battery_status::NO_DATA,
                inside,
                "battery at {t}"
            );
            if inside {
                silent += 1;
            } else {
                heard += 1;
            }
        }
    }
    assert_eq!(silent, 20, "0.2 s of 100 Hz battery samples");
    assert!(heard > 20);
}

#[test]
fn every_disturbance_is_deterministic_and_off_without_noise() {
    let run = |noise: bool, seed: u64| {
        let mut pl = free(Profile::named("gusty").unwrap(), seed, noise);
        let om = pl.hover_omega();
        let pwm = pl.true_pwm_for(om);
        pl.place([0.0, 0.0, 0.8], [0.0; 3], [0.0; 3], [om; 4]);
        (0..2000)
            .map(|_| {
                let f = *pl.step(&[pwm; 4]);
                (f.truth, f.flow, f.range, f.battery, pl.wind())
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(run(true, 3), run(true, 3));
    assert_ne!(run(true, 3), run(true, 4));
    let clean = run(false, 3);
    assert!(
        clean.iter().all(|x| x.4 == [0.0; 3]),
        "no air without noise"
    );
    assert_eq!(clean, run(false, 4), "nothing random without noise");
}

#[test]
fn bad_profile_values_name_the_file_and_the_key() {
    let dir = std::env::temp_dir().join(format!("plant-badprofile-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let text = crate::profile::INDOOR;
    for (from, to, key) in [
        (
            "turbulence_sigma = 0.1",
            "turbulence_sigma = -0.1",
            "air.turbulence_sigma",
        ),
        ("\"944999999449\",", "\"94x999999449\",", "flow.floor.map"),
        (
            "wind = [0.1, 0.0, 0.0]",
            "wind = [6.0, 0.0, 0.0]",
            "air.wind",
        ),
        (
            "kappa_sigma = 0.03",
            "kappa_sigma = -0.03",
            "spread.kappa_sigma",
        ),
        (
            "outlier_rate = 0.002",
            "outlier_rate = 1.5",
            "range.outlier_rate",
        ),
        (
            "internal_resistance = 0.13",
            "internal_resistance = -1",
            "battery.internal_resistance",
        ),
    ] {
        assert!(text.contains(from), "{from}");
        let path = dir.join("bad.toml");
        std::fs::write(&path, text.replacen(from, to, 1)).unwrap();
        let e = format!("{:#}", Profile::named(path.to_str().unwrap()).unwrap_err());
        assert!(e.contains("bad.toml") && e.contains(key), "{key}: {e}");
    }
    for bad in ["0", "17"] {
        let from = "frame_every = 6 ";
        let text = crate::profile::WRITEUP;
        assert!(text.contains(from), "{from}");
        let path = dir.join("bad.toml");
        std::fs::write(
            &path,
            text.replacen(from, &format!("frame_every = {bad} "), 1),
        )
        .unwrap();
        let e = format!("{:#}", Profile::named(path.to_str().unwrap()).unwrap_err());
        assert!(
            e.contains("bad.toml") && e.contains("flow.frame_every"),
            "{bad}: {e}"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// A sensor that images slower than its topic is read (`flow.frame_every`): the samples between
/// frames report no motion, and each frame carries the motion of its whole window, so that
/// it reports the rate a sensor imaging at every sample reports.
#[test]
fn a_slow_flow_sensor_reports_whole_frames() {
    let fly = |every: u32| {
        let mut prof = Profile::course();
        prof.flow.frame_every = every;
        prof.check().expect("valid");
        let mut p = Plant::new(
            prof,
            PlantOptions {
                seed: 7,
                noise: false,
                rig: Rig::Free,
            },
        );
        let om = p.hover_omega();
        p.place([0.0, 0.0, 0.5], [0.3, -0.2, 0.0], [0.0; 3], [om; 4]);
        let pw = p.true_pwm_for(om);
        (0..600)
            .filter_map(|_| p.step(&[pw; 4]).flow)
            .collect::<Vec<Flow>>()
    };
    let (one, six) = (fly(1), fly(6));
    assert_eq!(
        one.len(),
        six.len(),
        "the topic's rate is the sensor's reads"
    );
    assert!(one.len() >= 100);
    let period = TICK_S * FLOW.divider as f64;
    let first = six.iter().position(|f| f.valid == 1).expect("a frame");
    assert!(first < 6);
    let mut frames = 0;
    for (k, f) in six.iter().enumerate().skip(first) {
        if (k - first) % 6 != 0 {
            assert_eq!(
                (f.valid, f.counts),
                (0, [0, 0]),
                "sample {k}: between frames"
            );
            continue;
        }
        frames += 1;
        assert_eq!(f.valid, 1, "sample {k}: a frame");
        assert!((f.window_s - 6.0 * period).abs() < 1e-12);
        if k < 5 {
            continue;
        }
        for i in 0..2 {
            let fast: i64 = one[k - 5..=k].iter().map(|s| s.counts[i]).sum();
            assert!(
                (f.counts[i] - fast).abs() <= 1,
                "sample {k}, axis {i}: {} counts against {fast}",
                f.counts[i]
            );
        }
    }
    assert_eq!(frames, (six.len() - first).div_ceil(6));
    // the same rate: a frame's counts over its longer window
    let c = Profile::course().flow.rad_per_count;
    for i in 0..2 {
        let mean = |v: &[Flow], valid: bool| {
            let r: Vec<f64> = v
                .iter()
                .filter(|f| !valid || f.valid == 1)
                .map(|f| f.flow_rad_s[i])
                .collect();
            r.iter().sum::<f64>() / r.len() as f64
        };
        let (a, b) = (mean(&one, false), mean(&six, true));
        assert!(
            a.abs() > 0.2,
            "axis {i}: the vehicle translates ({a} rad/s)"
        );
        assert!(
            (a - b).abs() < c / (6.0 * period),
            "axis {i}: {a} against {b} rad/s"
        );
    }
}
