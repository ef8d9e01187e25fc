//! Physics checks of the plant's fidelity effects, each against its own closed form: the
//! speed-dependent motor lag, the rotor drag at each hub, the rotors' inertia and the yaw torque
//! from rotor speed; and the strict parsing of their keys.

use crate::*;
use ipc_types::*;

fn ideal(profile: Profile, rig: Rig) -> Plant {
    Plant::new(
        profile,
        PlantOptions {
            seed: 7,
            noise: false,
            rig,
        },
    )
}

fn with(edit: impl FnOnce(&mut Profile)) -> Profile {
    let mut p = Profile::course();
    edit(&mut p);
    p.check().expect("the edited profile is valid");
    p
}

/// drone-models' `cf2x_L250` rotor model in rad/s: spinning up a linear lag of 1/7.3556 s,
/// spinning down the quadratic term alone, 2.4444e-4 /(RPM·s) = 2.334e-3 /((rad/s)·s).
const DM_TAU_UP: f64 = 1.0 / 7.355623702172756;
const DM_B_DOWN: f64 = 0.00024443862952110715 * 60.0 / std::f64::consts::TAU;

/// The lag with a quadratic term follows its ODE dΩ/dt = (c − Ω)/τ + b(c² − Ω²), integrated
/// here by fine RK4 (independent of the plant's closed form), spinning up and down.
#[test]
fn speed_dependent_lag_follows_its_ode() {
    let prof = with(|p| {
        p.motor.tau_up = 0.05;
        p.motor.tau_down = f64::INFINITY;
        p.motor.lag_quadratic = [1.0e-4, DM_B_DOWN];
    });
    for (w0, w1) in [(1000.0, 1900.0), (1900.0, 1000.0), (1500.0, 0.0)] {
        let mut p = ideal(prof.clone(), Rig::Stand);
        p.place([0.0, 0.0, 1.0], [0.0; 3], [0.0; 3], [w0; 4]);
        let pwm = if w1 > 0.0 { p.true_pwm_for(w1) } else { 0.0 };
        let (inv_tau, b) = if w1 > w0 {
            (1.0 / 0.05, 1.0e-4)
        } else {
            (0.0, DM_B_DOWN)
        };
        let f = |o: f64| (w1 - o) * inv_tau + b * (w1 * w1 - o * o);
        let (mut o, n, dt) = (w0, 200, TICK_S / 200.0);
        let mut worst = 0.0f64;
        for _ in 0..150 {
            let got = p.step(&[pwm; 4]).truth.rotor_speed[0];
            for _ in 0..n {
                let k1 = f(o);
                let k2 = f(o + k1 * dt / 2.0);
                let k3 = f(o + k2 * dt / 2.0);
                let k4 = f(o + k3 * dt);
                o += (k1 + 2.0 * k2 + 2.0 * k3 + k4) * dt / 6.0;
            }
            worst = worst.max((got - o).abs() / (w1 - w0).abs());
        }
        assert!(worst < 1e-9, "{w0} -> {w1}: {worst:e} of the step apart");
    }
}

/// With drone-models' numbers, a small step down at hover speed settles with the time constant
/// it identifies, 1/(2bΩ) ≈ 0.108 s at 1983 rad/s, and a step up with 0.136 s.
#[test]
fn drone_models_lag_has_its_time_constants() {
    let prof = with(|p| {
        p.motor.tau_up = DM_TAU_UP;
        p.motor.tau_down = f64::INFINITY;
        p.motor.lag_quadratic = [0.0, DM_B_DOWN];
    });
    let w = 1983.0;
    for (w1, tau) in [(w - 1.0, 1.0 / (2.0 * DM_B_DOWN * w)), (w + 1.0, DM_TAU_UP)] {
        let mut p = ideal(prof.clone(), Rig::Stand);
        p.place([0.0, 0.0, 1.0], [0.0; 3], [0.0; 3], [w; 4]);
        let pwm = p.true_pwm_for(w1);
        let ticks = (tau / TICK_S).round() as usize;
        let mut o = w;
        for _ in 0..ticks {
            o = p.step(&[pwm; 4]).truth.rotor_speed[0];
        }
        let frac = (o - w) / (w1 - w);
        let expect = 1.0 - (-(ticks as f64 * TICK_S) / tau).exp();
        assert!((frac - expect).abs() < 2e-3, "τ {tau}: {frac} vs {expect}");
    }
    assert!((1.0 / (2.0 * DM_B_DOWN * w) - 0.108).abs() < 0.001);
}

/// Rotor drag at the hubs damps the body's rotation: a roll rate ω makes each hub move
/// vertically at ±l·ω, and the z drag −Ω·K_z·l·ω at ±l gives −4·Ω·K_z·l²·ω (rotorpy's H force;
/// ≈ 0.4 /s on the course vehicle at hover). Without rotation it is the drag at the centre.
#[test]
fn hub_drag_damps_rotation() {
    let on = with(|p| p.aero.hub_drag = true);
    let mut p = ideal(on.clone(), Rig::Free);
    let om = p.hover_omega();
    p.place([0.0, 0.0, 1.0], [0.0; 3], [0.0; 3], [om; 4]);
    let l = on.body.arm_length;
    let (kxy, kz) = (on.aero.drag[0], on.aero.drag[2]);
    let (jx, jz) = (on.body.inertia[0][0], on.body.inertia[2][2]);
    let (_, dw) = p.accelerations([1.0, 0.0, 0.0], [om; 4]);
    let expect = -4.0 * om * kz * l * l / jx;
    assert!(
        (dw.x - expect).abs() < 1e-12 * expect.abs(),
        "{} vs {expect}",
        dw.x
    );
    assert!(
        (0.35..0.45).contains(&-expect),
        "rate damping {} /s",
        -expect
    );
    // a yaw rate: each hub moves tangentially at √2·l·ω, the x/y drag opposes it
    let (_, dw) = p.accelerations([0.0, 0.0, 1.0], [om; 4]);
    let expect = -4.0 * om * kxy * 2.0 * l * l / jz;
    assert!(
        (dw.z - expect).abs() < 1e-12 * expect.abs(),
        "{} vs {expect}",
        dw.z
    );
    // translation alone: the same force as the drag at the centre, and no torque
    let mut off = ideal(Profile::course(), Rig::Free);
    off.place([0.0, 0.0, 1.0], [0.5, -0.3, 0.2], [0.0; 3], [om; 4]);
    p.place([0.0, 0.0, 1.0], [0.5, -0.3, 0.2], [0.0; 3], [om; 4]);
    let (dv_on, dw_on) = p.accelerations([0.0; 3], [om; 4]);
    let (dv_off, _) = off.accelerations([0.0; 3], [om; 4]);
    assert!((dv_on - dv_off).norm() < 1e-12, "{dv_on} vs {dv_off}");
    assert!(dw_on.norm() < 1e-12, "{dw_on}");
    // a roll pulse's rate decays as e^{−d·t} with the rotors held at hover
    p.place([0.0, 0.0, 1.0], [0.0; 3], [0.0; 3], [om; 4]);
    p.accelerations([1.0, 0.0, 0.0], [om; 4]);
    let pwm = p.true_pwm_for(om);
    let ticks = 250;
    let mut wx = 0.0;
    for _ in 0..ticks {
        wx = p.step(&[pwm; 4]).truth.body_rates[0];
    }
    let d = 4.0 * om * kz * l * l / jx;
    let expect = (-d * ticks as f64 * TICK_S).exp();
    assert!((wx - expect).abs() < 2e-3, "{wx} vs {expect}");
}

/// The rotors' inertia: about body z the body and rotors keep their angular momentum, so a yaw
/// command's rate differs from the one without it by J_r·(h(t) − h(0))/J_z exactly, h = Σ s_i·Ω_i
/// (the reaction torque of the rotors' acceleration); with a roll rate ω_x and h ≠ 0 the
/// gyroscopic torque −ω × ΣH_i pitches the body at −J_r·h·ω_x/J_y.
#[test]
fn rotor_inertia_reacts_and_precesses() {
    let jr = 3.452e-8; // drone-models' prop_inertia
    let on = with(|p| p.motor.rotor_inertia = jr);
    let jz = on.body.inertia[2][2];
    let mut a = ideal(on.clone(), Rig::Free);
    let mut b = ideal(Profile::course(), Rig::Free);
    let om = a.hover_omega();
    for p in [&mut a, &mut b] {
        p.place([0.0, 0.0, 1.0], [0.0; 3], [0.0; 3], [om; 4]);
    }
    let d = 150.0;
    let pwm = [om + d, om - d, om + d, om - d].map(|w| a.true_pwm_for(w));
    let mut worst = 0.0f64;
    let mut seen = 0.0f64;
    for _ in 0..100 {
        let fa = a.step(&pwm).truth;
        let fb = b.step(&pwm).truth;
        let r = fa.rotor_speed;
        let h = r[0] - r[1] + r[2] - r[3];
        let expect = jr * h / jz;
        let diff = fa.body_rates[2] - fb.body_rates[2];
        worst = worst.max((diff - expect).abs());
        seen = seen.max(expect.abs());
        assert!(fa.body_rates[0].abs() < 1e-12 && fa.body_rates[1].abs() < 1e-12);
    }
    assert!(seen > 0.05, "the reaction is not exercised: {seen} rad/s");
    assert!(
        worst < 1e-9 * seen,
        "{worst:e} rad/s off the angular momentum's balance"
    );
    // the gyroscopic torque at steady rotor speeds
    let mut p = ideal(on.clone(), Rig::Free);
    let speeds = [om + d, om - d, om + d, om - d];
    p.place([0.0, 0.0, 1.0], [0.0; 3], [0.0; 3], speeds);
    let (_, dw) = p.accelerations([2.0, 0.0, 0.0], speeds);
    let h = 4.0 * d;
    let expect = -jr * h * 2.0 / on.body.inertia[1][1];
    assert!(
        (dw.y - expect).abs() < 1e-12 * expect.abs(),
        "{} vs {expect}",
        dw.y
    );
    let (_, dw) = p.accelerations([0.0, 2.0, 0.0], speeds);
    let expect = jr * h * 2.0 / on.body.inertia[0][0];
    assert!(
        (dw.x - expect).abs() < 1e-12 * expect.abs(),
        "{} vs {expect}",
        dw.x
    );
}

/// Yaw torque from rotor speed: in ground effect the thrust grows but a rotor's drag torque at
/// the same speed does not (k·κ·Ω²); from thrust it grows with the ground-effect gain.
#[test]
fn yaw_torque_from_speed_ignores_ground_effect() {
    let on = with(|p| p.aero.yaw_torque_from_speed = true);
    let (k, kappa, jz) = (
        on.body.yaw_torque_ratio,
        on.motor.kappa,
        on.body.inertia[2][2],
    );
    let speeds = [1500.0, 1400.0, 1500.0, 1400.0];
    let free = k * kappa * 2.0 * (1500.0f64.powi(2) - 1400.0f64.powi(2)) / jz;
    for z in [1.0, 0.01] {
        let mut a = ideal(on.clone(), Rig::Free);
        a.place([0.0, 0.0, z], [0.0; 3], [0.0; 3], speeds);
        let (_, dw) = a.accelerations([0.0; 3], speeds);
        assert!(
            (dw.z - free).abs() < 1e-12 * free,
            "{z} m: {} vs {free}",
            dw.z
        );
        let mut b = ideal(Profile::course(), Rig::Free);
        b.place([0.0, 0.0, z], [0.0; 3], [0.0; 3], speeds);
        let (_, dw) = b.accelerations([0.0; 3], speeds);
        if z < 0.1 {
            assert!(
                dw.z > 1.05 * free,
                "from thrust in ground effect: {} vs {free}",
                dw.z
            );
        } else {
            assert!((dw.z - free).abs() < 1e-12 * free);
        }
    }
}

/// Bad values of the new keys: a clear error naming the file and the key.
#[test]
fn bad_fidelity_keys_name_file_and_key() {
    let text = Profile::course_text();
    let cases = [
        ("tau_down = 0.03 ", "tau_down = inf ", "motor.tau_down"),
        (
            "speed_noise = 0.002",
            "speed_noise = 0.002\nlag_quadratic = [0.0, -1e-3]",
            "motor.lag_quadratic",
        ),
        (
            "speed_noise = 0.002",
            "speed_noise = 0.002\nrotor_inertia = -1e-8",
            "motor.rotor_inertia",
        ),
        (
            "speed_noise = 0.002",
            "speed_noise = 0.002\nrotor_inertia = 1.0",
            "motor.rotor_inertia",
        ),
        (
            "rotor_height = 0.03",
            "rotor_height = 0.03\nhub_drag = 1",
            "hub_drag",
        ),
        (
            "rotor_height = 0.03",
            "rotor_height = 0.03\nyaw_torque_from_speed = \"yes\"",
            "yaw_torque_from_speed",
        ),
        (
            "speed_noise = 0.002",
            "speed_noise = 0.002\nlag_quadratc = [0.0, 1e-3]",
            "lag_quadratc",
        ),
    ];
    for (from, to, key) in cases {
        assert!(text.contains(from), "{from}");
        let bad = text.replacen(from, to, 1);
        let dir = std::env::temp_dir().join(format!("plant-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("bad.toml");
        std::fs::write(&path, &bad).unwrap();
        let e = format!("{:#}", Profile::load(&path).unwrap_err());
        assert!(e.contains("bad.toml") && e.contains(key), "{key}: {e}");
        std::fs::remove_file(&path).ok();
    }
}
