//! Closed-form checks of the plant.

use crate::profile::GRAVITY;
use crate::*;
use ipc_types::*;

fn plant(noise: bool, rig: Rig) -> Plant {
    Plant::new(
        Profile::course(),
        PlantOptions {
            seed: 7,
            noise,
            rig,
        },
    )
}

fn run(p: &mut Plant, pwm: [f64; 4], ticks: usize) -> Vec<Frame> {
    (0..ticks).map(|_| *p.step(&pwm)).collect()
}

fn std_dev(x: &[f64]) -> f64 {
    let m = x.iter().sum::<f64>() / x.len() as f64;
    (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (x.len() - 1) as f64).sqrt()
}

#[test]
fn free_fall_from_rest() {
    let mut p = plant(false, Rig::Free);
    p.place([0.0, 0.0, 2.0], [0.0; 3], [0.0; 3], [0.0; 4]);
    let f = run(&mut p, [0.0; 4], 250); // 0.5 s
    let t = 0.5;
    let z = f.last().unwrap().truth.position[2];
    assert!((z - (2.0 - 0.5 * GRAVITY * t * t)).abs() < 1e-9, "z = {z}");
    let vz = f.last().unwrap().truth.velocity[2];
    assert!((vz + GRAVITY * t).abs() < 1e-9);
    // a falling accelerometer reads zero specific force
    let a = f.last().unwrap().imu.accel_g;
    assert!(a.iter().all(|x| x.abs() < 1e-9), "{a:?}");
}

#[test]
fn hover_pwm_holds_altitude() {
    let mut p = plant(false, Rig::Free);
    let om = p.hover_omega();
    let pwm = p.true_pwm_for(om);
    p.place([0.0, 0.0, 1.0], [0.0; 3], [0.0; 3], [om; 4]);
    let f = run(&mut p, [pwm; 4], 1000);
    let last = f.last().unwrap().truth;
    assert!((last.position[2] - 1.0).abs() < 1e-6, "{:?}", last.position);
    assert!(last.euler.iter().all(|a| a.abs() < 1e-9));
    assert!((pwm - 137.2).abs() < 0.5, "hover PWM {pwm}");
}

#[test]
fn roll_torque_gives_j_alpha() {
    let mut p = plant(false, Rig::Free);
    let om = p.hover_omega();
    let d = 30.0;
    // rotors 1 and 4 (left, +y) faster, 2 and 3 slower: positive roll torque
    let speeds = [om + d, om - d, om - d, om + d];
    let pwm: [f64; 4] = std::array::from_fn(|i| p.true_pwm_for(speeds[i]));
    p.place([0.0, 0.0, 1.0], [0.0; 3], [0.0; 3], speeds);
    let f = run(&mut p, pwm, 5);
    let prof = Profile::course();
    let k = prof.motor.kappa;
    let l = prof.body.arm_length;
    let t: Vec<f64> = speeds.iter().map(|w| k * w * w).collect();
    let tau_x = l * (t[0] - t[1] - t[2] + t[3]);
    let alpha = tau_x / prof.body.inertia[0][0];
    let wx = f.last().unwrap().truth.body_rates[0];
    let expect = alpha * 5.0 * TICK_S;
    assert!(wx > 0.0, "roll rate must be positive, got {wx}");
    assert!((wx - expect).abs() / expect < 1e-3, "{wx} vs {expect}");
    let r = f.last().unwrap().truth.body_rates;
    assert!(r[1].abs() < 1e-9 && r[2].abs() < 1e-9, "{r:?}");
}

#[test]
fn motor_step_has_configured_time_constant() {
    let mut p = plant(false, Rig::Stand);
    let prof = Profile::course();
    let w0 = 1000.0;
    let w1 = 1800.0;
    p.place([0.0, 0.0, 1.0], [0.0; 3], [0.0; 3], [w0; 4]);
    let tau = prof.motor.tau_up;
    let ticks = (tau / TICK_S).round() as usize;
    let pw = p.true_pwm_for(w1);
    let f = run(&mut p, [pw; 4], ticks);
    let frac = (f.last().unwrap().truth.rotor_speed[0] - w0) / (w1 - w0);
    let expect = 1.0 - (-(ticks as f64 * TICK_S) / tau).exp();
    assert!((frac - expect).abs() < 1e-9, "{frac} vs {expect}");
    // the tachometer reads the rotor speed
    assert!(
        (f.last().unwrap().tacho.unwrap().rotor_speed[2] - f.last().unwrap().truth.rotor_speed[2])
            .abs()
            < 1e-9
    );
}

#[test]
fn rests_on_floor_then_lifts_off() {
    let mut p = plant(false, Rig::Free);
    let om = p.hover_omega();
    let pw = p.true_pwm_for(om * 0.8);
    let f = run(&mut p, [pw; 4], 500);
    if let Some(bad) = f
        .iter()
        .find(|fr| !(fr.truth.on_ground == 1 && fr.truth.position[2] == 0.0))
    {
        panic!("{:?}", bad.truth);
    }
    let pw = p.true_pwm_for(om * 1.1);
    let f = run(&mut p, [pw; 4], 500);
    assert!(f
        .iter()
        .any(|fr| fr.truth.events & truth_events::LIFTOFF != 0));
    let last = f.last().unwrap().truth;
    assert!(
        last.on_ground == 0 && last.position[2] > 0.2,
        "{:?}",
        last.position
    );
    // on the floor the accelerometer reads +1 g up
    let mut p = plant(false, Rig::Free);
    let fr = run(&mut p, [0.0; 4], 2);
    assert!((fr[1].imu.accel_g[2] * G0 - GRAVITY).abs() < 1e-12);
}

#[test]
fn wall_collision_ends_run_with_impact_speed() {
    let mut p = plant(false, Rig::Free);
    let om = p.hover_omega();
    p.place([1.3, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0; 3], [om; 4]);
    let pw = p.true_pwm_for(om);
    let f = run(&mut p, [pw; 4], 200);
    let hit = f
        .iter()
        .find(|fr| fr.truth.events & truth_events::COLLISION != 0)
        .expect("collision");
    assert!(
        (hit.truth.impact_speed - 1.0).abs() < 0.05,
        "{}",
        hit.truth.impact_speed
    );
    assert!(hit.truth.events & truth_events::END != 0);
    assert!(p.ended());
    // the wall is at 1.5 m minus the collision radius
    assert!((hit.truth.position[0] - 1.45).abs() < 0.01);
}

#[test]
fn hard_touchdown_is_a_crash() {
    let mut p = plant(false, Rig::Free);
    p.place([0.0, 0.0, 0.5], [0.0; 3], [0.0; 3], [0.0; 4]);
    let f = run(&mut p, [0.0; 4], 300);
    let t = f
        .iter()
        .find(|fr| fr.truth.events & truth_events::TOUCHDOWN != 0)
        .unwrap();
    assert!(
        t.truth.events & truth_events::CRASH != 0,
        "3 m/s touchdown must crash"
    );
    assert!((t.truth.impact_speed - (2.0 * GRAVITY * 0.5f64).sqrt()).abs() < 0.02);
}

#[test]
fn gyro_sigma_motors_off_and_at_hover() {
    let mut p = plant(true, Rig::Stand);
    let f = run(&mut p, [0.0; 4], 5000);
    for ax in 0..3 {
        let x: Vec<f64> = f
            .iter()
            .map(|fr| fr.imu.gyro_dps[ax].to_radians())
            .collect();
        let s = std_dev(&x);
        assert!(
            (s - 0.0010).abs() < 0.0001,
            "axis {ax} motors off sigma {s}"
        );
    }
    let om = p.hover_omega();
    let pwm = p.true_pwm_for(om);
    run(&mut p, [pwm; 4], 500); // spin up
    let f = run(&mut p, [pwm; 4], 10000);
    let want = [0.0235, 0.0235, 0.0054];
    for ax in 0..3 {
        let x: Vec<f64> = f
            .iter()
            .map(|fr| fr.imu.gyro_dps[ax].to_radians())
            .collect();
        let s = std_dev(&x);
        assert!(
            (s - want[ax]).abs() / want[ax] < 0.08,
            "axis {ax} hover sigma {s}, want {}",
            want[ax]
        );
    }
}

#[test]
fn accelerometer_at_rest_reads_9_8196() {
    let mut p = plant(true, Rig::Free);
    let f = run(&mut p, [0.0; 4], 5000);
    let mag: f64 = f
        .iter()
        .map(|fr| {
            fr.imu
                .accel_g
                .iter()
                .map(|a| (a * G0).powi(2))
                .sum::<f64>()
                .sqrt()
        })
        .sum::<f64>()
        / f.len() as f64;
    assert!((mag - 9.8196).abs() < 0.002, "{mag}");
}

#[test]
fn noise_off_gives_exact_truth() {
    let mut p = plant(false, Rig::Free);
    let om = p.hover_omega();
    p.place(
        [0.2, -0.1, 0.8],
        [0.1, 0.05, 0.0],
        [0.05, -0.03, 0.2],
        [om; 4],
    );
    let pw = p.true_pwm_for(om);
    let f = run(&mut p, [pw; 4], 10);
    for fr in &f {
        for i in 0..3 {
            // IMU is the mean of the two 1 kHz samples: equal to the truth within the tick's change
            assert!((fr.imu.gyro_dps[i].to_radians() - fr.truth.body_rates[i]).abs() < 1e-3);
        }
        if let Some(r) = fr.range {
            let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                fr.truth.quaternion[0],
                fr.truth.quaternion[1],
                fr.truth.quaternion[2],
                fr.truth.quaternion[3],
            ));
            let up = q.transform_vector(&nalgebra::Vector3::z()).z;
            assert!((r.distance_m - fr.truth.position[2] / up).abs() < 1e-12);
        }
    }
    // at rest with noise off the gyro is exactly zero and the accelerometer exactly 1 g
    let mut p = plant(false, Rig::Free);
    let f = run(&mut p, [0.0; 4], 3);
    assert_eq!(f[2].imu.gyro_dps, [0.0; 3]);
    assert_eq!(f[2].imu.accel_g[0], 0.0);
}

#[test]
fn flow_counts_track_translation() {
    let mut p = plant(false, Rig::Free);
    let om = p.hover_omega();
    p.place([0.0, 0.0, 0.5], [0.2, 0.0, 0.0], [0.0; 3], [om; 4]);
    let pw = p.true_pwm_for(om);
    let f = run(&mut p, [pw; 4], 100);
    let flows: Vec<f64> = f
        .iter()
        .filter_map(|fr| fr.flow)
        .skip(1)
        .map(|fl| fl.flow_rad_s[0])
        .collect();
    let mean = flows.iter().sum::<f64>() / flows.len() as f64;
    // σ1 = −v/Δ = −0.4 rad/s, quantised to counts of 0.244 rad/s per window, residue carried
    assert!((mean + 0.4).abs() < 0.02, "{mean}");
}

#[test]
fn pendulum_balances_thrust_against_gravity() {
    let mut p = plant(false, Rig::Pendulum);
    let prof = Profile::course();
    let w = 1300.0;
    let pwm = p.true_pwm_for(w);
    let f = run(&mut p, [pwm; 4], 15000); // 30 s to settle
    let t = 4.0 * prof.motor.kappa * w * w;
    let beta = (t / (prof.body.mass * GRAVITY)).asin();
    let a = f.last().unwrap().imu.accel_g;
    let a_z = a[2] * G0;
    assert!(
        (a_z - GRAVITY * beta.sin()).abs() < 1e-4,
        "{a_z} vs {}",
        GRAVITY * beta.sin()
    );
    assert!(
        (a[1] * G0 - GRAVITY * beta.cos()).abs() < 1e-4,
        "a_y {} vs {}",
        a[1] * G0,
        GRAVITY * beta.cos()
    );
    // the write-up's reduction: T = m·a_z
    assert!((prof.body.mass * a_z - t).abs() / t < 1e-3);
}

#[test]
fn same_seed_same_stream_other_seed_differs() {
    let go = |seed| {
        let mut p = Plant::new(
            Profile::course(),
            PlantOptions {
                seed,
                noise: true,
                rig: Rig::Free,
            },
        );
        run(&mut p, [150.0; 4], 300)
            .iter()
            .map(|f| f.truth.position[2])
            .collect::<Vec<_>>()
    };
    assert_eq!(go(3), go(3));
    let imu = |seed| {
        let mut p = Plant::new(
            Profile::course(),
            PlantOptions {
                seed,
                noise: true,
                rig: Rig::Free,
            },
        );
        run(&mut p, [0.0; 4], 10)
            .iter()
            .map(|f| f.imu.gyro_dps[0])
            .collect::<Vec<_>>()
    };
    assert_ne!(imu(3), imu(4));
}

#[test]
fn malformed_profile_names_file_and_key() {
    let bad = Profile::course_text().replace("mass = 0.032", "mas = 0.032");
    let e = parse_toml::<Profile>(&bad, "my.toml")
        .unwrap_err()
        .to_string();
    assert!(e.contains("my.toml") && e.contains("mas"), "{e}");
    let missing = Profile::course_text().replace("kappa = 3.8493e-8", "");
    let e = parse_toml::<Profile>(&missing, "my.toml")
        .unwrap_err()
        .to_string();
    assert!(e.contains("kappa"), "{e}");
}

/// The free rig with every noise source off (seed 7).
fn free_without_noise() -> PlantOptions {
    PlantOptions {
        seed: 7,
        noise: false,
        rig: Rig::Free,
    }
}

/// Places the plants at 1.2 m, at rest, rotors at hover speed; the hover PWM.
fn place_at_hover<const N: usize>(plants: [&mut Plant; N]) -> f64 {
    let hover = plants[0].true_pwm_for(plants[0].hover_omega());
    let omega = [plants[0].hover_omega(); 4];
    for p in plants {
        p.place([0.0, 0.0, 1.2], [0.0; 3], [0.0; 3], omega);
    }
    hover
}

/// Tick `k` of an open-loop roll-and-pitch manoeuvre about `hover` (two tones, 3 and 4.1 Hz:
/// body rates beyond 1.5 rad/s within 1.5 s).
fn manoeuvre(hover: f64, k: u64) -> [f64; 4] {
    let t = k as f64 * TICK_S;
    let a = 6.0 * (2.0 * std::f64::consts::PI * 3.0 * t).cos();
    let b = 6.0 * (2.0 * std::f64::consts::PI * 4.1 * t).cos();
    [hover + a + b, hover - a + b, hover - a - b, hover + a - b]
}

/// The integration error of the default substeps against a 16× finer reference, over 1.5 s of an
/// open-loop manoeuvre that rolls and pitches the vehicle at up to ~1.8 rad/s while the rotors
/// lag their commands (noise off, so the only difference is the integrator).
#[test]
fn integration_error_of_the_default_substeps() {
    let opts = free_without_noise();
    let mut coarse = Plant::new(Profile::course(), opts);
    let mut fine = Plant::with_substeps(Profile::course(), opts, 16 * crate::sim::SUBSTEPS);
    let hover = place_at_hover([&mut coarse, &mut fine]);
    let (mut dp, mut dq, mut dw, mut max_rate) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for k in 0..750 {
        let pwm = manoeuvre(hover, k);
        let (c, f) = (coarse.step(&pwm).truth, fine.step(&pwm).truth);
        assert!(
            !coarse.ended() && !fine.ended(),
            "tick {k}: the manoeuvre hit the room at {:?}",
            c.position
        );
        for i in 0..3 {
            dp = dp.max((c.position[i] - f.position[i]).abs());
            dw = dw.max((c.body_rates[i] - f.body_rates[i]).abs());
            max_rate = max_rate.max(c.body_rates[i].abs());
        }
        // rotation angle between the two attitudes, 2·|q_c − q_f| for small angles (acos of
        // the dot product would bottom out at ~1e-8 rad)
        let sign = if (0..4)
            .map(|i| c.quaternion[i] * f.quaternion[i])
            .sum::<f64>()
            < 0.0
        {
            -1.0
        } else {
            1.0
        };
        let d2: f64 = (0..4)
            .map(|i| (c.quaternion[i] - sign * f.quaternion[i]).powi(2))
            .sum();
        dq = dq.max(2.0 * d2.sqrt());
    }
    eprintln!("max rate {max_rate:.2} rad/s; error: position {dp:.3e} m, attitude {dq:.3e} rad, rate {dw:.3e} rad/s");
    assert!(
        max_rate > 1.5,
        "the manoeuvre is not aggressive: {max_rate} rad/s"
    );
    assert!(dp < 1e-9, "position error {dp} m");
    assert!(dq < 1e-9, "attitude error {dq} rad");
    assert!(dw < 1e-8, "rate error {dw} rad/s");
}

/// A shortcut of the rigid body's derivative follows the general path (set by `general`) to
/// rounding over an aggressive manoeuvre that flies at up to `min_speed` m/s.
fn shortcut_matches_the_general_path(general_path: fn(&mut Plant), min_speed: f64) {
    let opts = free_without_noise();
    let mut fast = Plant::new(Profile::course(), opts);
    let mut general = Plant::new(Profile::course(), opts);
    general_path(&mut general);
    let hover = place_at_hover([&mut fast, &mut general]);
    let (mut dp, mut dv, mut dw) = (0.0f64, 0.0f64, 0.0f64);
    let (mut max_rate, mut max_speed) = (0.0f64, 0.0f64);
    for k in 0..750 {
        let pwm = manoeuvre(hover, k);
        let (f, g) = (fast.step(&pwm).truth, general.step(&pwm).truth);
        for i in 0..3 {
            dp = dp.max((f.position[i] - g.position[i]).abs());
            dv = dv.max((f.velocity[i] - g.velocity[i]).abs());
            dw = dw.max((f.body_rates[i] - g.body_rates[i]).abs());
            max_rate = max_rate.max(f.body_rates[i].abs());
        }
        max_speed = max_speed.max(f.velocity.iter().map(|v| v * v).sum::<f64>().sqrt());
    }
    assert!(
        max_rate > 1.5 && max_speed > min_speed,
        "the manoeuvre is not aggressive: {max_rate} rad/s, {max_speed} m/s"
    );
    assert!(
        dp < 1e-12 && dv < 1e-12 && dw < 1e-10,
        "position {dp:e} m, velocity {dv:e} m/s, rate {dw:e} rad/s apart"
    );
}

/// The diagonal-inertia shortcut (the course vehicle) follows the general 3×3 path.
#[test]
fn diagonal_inertia_shortcut_matches_the_general_path() {
    shortcut_matches_the_general_path(Plant::use_general_inertia, 0.0);
}

/// The drag shortcut for K_x = K_y (every profile) follows R·(−K·Rᵀv)·ΣΩ, while the
/// vehicle moves (the drag is then a sizeable share of the horizontal force).
#[test]
fn axisymmetric_drag_shortcut_matches_the_general_path() {
    shortcut_matches_the_general_path(Plant::use_general_drag, 0.2);
}

/// The derivative kept from the IMU sample for the next substep and the frame
/// (`Plant::last_deriv`) changes no bit of a flight: noise on, from the floor through lift-off,
/// an aggressive manoeuvre, motors off and the touchdown, every frame equals the one of a plant
/// that takes every derivative afresh.
#[test]
fn the_derivative_cache_changes_no_bit_of_a_flight() {
    let opts = PlantOptions {
        seed: 11,
        noise: true,
        rig: Rig::Free,
    };
    let mut cached = Plant::new(Profile::course(), opts);
    let mut fresh = Plant::new(Profile::course(), opts);
    fresh.no_deriv_cache = true;
    let hover = cached.true_pwm_for(cached.hover_omega());
    let (mut airborne, mut touchdowns) = (0, 0);
    for k in 0..2000u64 {
        let pwm = match k {
            0..=199 => [hover * 1.15; 4],
            200..=949 => manoeuvre(hover, k),
            950..=1099 => [hover; 4],
            _ => [0.0; 4],
        };
        let (a, b) = (*cached.step(&pwm), *fresh.step(&pwm));
        assert_eq!(format!("{a:?}"), format!("{b:?}"), "tick {k}");
        airborne += (a.truth.on_ground == 0) as usize;
        touchdowns += (a.truth.events & truth_events::TOUCHDOWN != 0) as usize;
        if cached.ended() {
            break;
        }
    }
    assert!(airborne > 500, "the vehicle flew {airborne} ticks");
    assert!(touchdowns > 0, "no touchdown");
}

/// The RK4 stages' rotation: exact for a quaternion of any length (the stages' are off unit
/// length), nalgebra's rotation for a unit one.
#[test]
fn rotation_of_any_length_quaternion_is_its_unit_rotation() {
    use nalgebra::{Quaternion, UnitQuaternion, Vector3};
    let u = UnitQuaternion::from_euler_angles(0.3, -1.1, 2.5);
    let v = Vector3::new(0.7, -0.2, 1.9);
    for scale in [1.0, 1.0 + 1e-6, 0.5, 3.0] {
        let q: Quaternion<f64> = u.into_inner() * scale;
        let r = crate::sim::rotation_of(&q);
        assert!(
            (r * v - u * v).norm() < 1e-14,
            "scale {scale}: {:?} vs {:?}",
            r * v,
            u * v
        );
        assert!((r.tr_mul(&v) - u.inverse_transform_vector(&v)).norm() < 1e-14);
        assert!((r.transpose() * r - nalgebra::Matrix3::identity()).norm() < 1e-14);
    }
}

/// The truth's Euler angles, taken from the quaternion directly, are nalgebra's ZYX angles to
/// rounding over the whole sphere of attitudes (the pitch alone at and next to gimbal lock).
#[test]
fn euler_of_matches_nalgebras_euler_angles() {
    use nalgebra::UnitQuaternion;
    let wrap = |a: f64| {
        (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
    };
    let mut checked = 0;
    let half_pi = std::f64::consts::FRAC_PI_2;
    let pitches = (-12..=12)
        .map(|k| k as f64 * half_pi / 12.0)
        .chain([half_pi - 1e-7, -half_pi + 1e-7]);
    for pitch in pitches {
        for roll in (-11..=11).map(|k| k as f64 * 0.28) {
            for yaw in (-11..=11).map(|k| k as f64 * 0.28) {
                let q = UnitQuaternion::from_euler_angles(roll, pitch, yaw);
                let (r, p, y) = q.euler_angles();
                let e = crate::sim::euler_of(&q);
                // at (and within 1e-3 rad of) gimbal lock only roll ± yaw is defined, both from
                // rounding-size entries: there the two agree on the pitch (to the asin's
                // rounding near ±1)
                let near_lock = pitch.abs() >= half_pi - 1e-3;
                let tol = if near_lock { 1e-7 } else { 1e-12 };
                assert!((e[1] - p).abs() < tol, "pitch {e:?} vs {:?}", (r, p, y));
                if !near_lock {
                    assert!(
                        wrap(e[0] - r).abs() < tol && wrap(e[2] - y).abs() < tol,
                        "{:?}: {e:?} vs {:?}",
                        (roll, pitch, yaw),
                        (r, p, y)
                    );
                    // and they give back the attitude
                    let back = UnitQuaternion::from_euler_angles(e[0], e[1], e[2]);
                    assert!(back.angle_to(&q) < 1e-12, "{:?}: {e:?}", (roll, pitch, yaw));
                }
                checked += 1;
            }
        }
    }
    assert_eq!(checked, 27 * 23 * 23);
}

/// The substep's normalisation gives a unit quaternion to rounding, on both of its paths: near
/// unit length (the series) and far from it (the exact formula).
#[test]
fn normalized_gives_unit_length_to_rounding() {
    use nalgebra::{Quaternion, UnitQuaternion};
    let u = UnitQuaternion::from_euler_angles(0.3, -1.1, 2.5).into_inner();
    for scale in [
        1.0,
        1.0 + 2e-16,
        1.0 - 3e-16,
        1.0 + 1e-9,
        1.0 - 4e-7,
        1.0 + 4.9e-7,
        0.5,
        3.0,
    ] {
        let q: Quaternion<f64> = u * scale;
        let n = crate::sim::normalized(q);
        assert!(
            (n.into_inner().norm() - 1.0).abs() <= 3.0 * f64::EPSILON,
            "scale {scale}: |q| {}",
            n.into_inner().norm()
        );
        // the direction is kept
        assert!(
            (n.into_inner() - u).norm() <= 4.0 * f64::EPSILON,
            "scale {scale}"
        );
    }
}
