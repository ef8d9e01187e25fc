//! Phases 1–3: identification recovers a profile the stack has never seen, the ρ search ends at
//! the grid's minimum, and the fits recover known coefficients.

use experiments::{attitude, identify, Ctx};
use plant::Profile;
use std::path::PathBuf;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("exp-test-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A vehicle unlike the course chain: other PWM map and thrust coefficient, slower motors.
fn generated_profile(dir: &std::path::Path) -> (PathBuf, f64, f64, f64) {
    let (a, b, k) = (-52.5, 0.1612, 4.41e-8);
    let text = Profile::course_text()
        .replace("pwm_offset = -69.3328", &format!("pwm_offset = {a}"))
        .replace("pwm_slope = 0.1446", &format!("pwm_slope = {b}"))
        .replace("kappa = 3.8493e-8", &format!("kappa = {k:e}"))
        .replace("tau_up = 0.03", "tau_up = 0.045")
        .replace("tau_down = 0.03", "tau_down = 0.055");
    assert!(text.contains("pwm_offset = -52.5") && text.contains("tau_up = 0.045"));
    let p = dir.join("generated.toml");
    std::fs::write(&p, text).unwrap();
    (p, a, b, k)
}

#[test]
fn identification_recovers_a_generated_profile_and_writes_only_the_out_dir() {
    let dir = tmp("identify");
    let (path, a, b, k) = generated_profile(&dir);
    let config_dir = quad_config::StackConfig::default_dir();
    let before = std::fs::read(config_dir.join("vehicle.toml")).unwrap();
    let ctx = Ctx {
        out_dir: dir.join("out"),
        vehicle: path.display().to_string(),
        config_dir: config_dir.clone(),
        gains: None,
        quick: false,
        seed: 7,
        backend: experiments::shard::Backend::Local,
    };
    let sec = identify::run(&ctx).unwrap();
    assert_eq!(sec.id, "identify");
    // the repository's config is untouched; the identified vehicle is in the out dir
    assert_eq!(
        before,
        std::fs::read(config_dir.join("vehicle.toml")).unwrap()
    );
    let v: quad_config::Vehicle =
        quad_config::load_toml(&ctx.out_dir.join("vehicle.toml")).unwrap();
    let rel = |x: f64, t: f64| ((x - t) / t).abs();
    assert!(rel(v.pwm_offset, a) < 0.01, "a = {} vs {a}", v.pwm_offset);
    assert!(rel(v.pwm_slope, b) < 0.01, "b = {} vs {b}", v.pwm_slope);
    assert!(rel(v.kappa, k) < 0.02, "κ = {} vs {k}", v.kappa);
    // the motor lag of the generated vehicle (45 ms up, 55 ms down), within 10 %
    assert!(rel(v.motor_tau_up, 0.045) < 0.1, "τ up {}", v.motor_tau_up);
    assert!(
        rel(v.motor_tau_down, 0.055) < 0.1,
        "τ down {}",
        v.motor_tau_down
    );
    // the course chain's bench supply
    assert!(rel(v.battery_ref_v, 4.1) < 1e-9, "{}", v.battery_ref_v);
    // the other keys came through unchanged
    let d = quad_config::StackConfig::defaults().vehicle;
    assert_eq!(
        (v.mass, v.arm_length, v.inertia),
        (d.mass, d.arm_length, d.inertia)
    );
    assert!(v.provenance.contains("experiment identify"));
    for f in &sec.figures {
        assert!(ctx.out_dir.join(f).exists(), "{}", f.display());
    }
    // the built-in mismatch profile too (slower motors, thrust loss above mid throttle, sag)
    let m = Profile::named("mismatch").unwrap();
    let id = identify::identify(&m, d.mass, d.gravity, 3, false);
    assert!(
        rel(id.pwm_offset, m.motor.pwm_offset) < 0.01,
        "{}",
        id.pwm_offset
    );
    assert!(
        rel(id.pwm_slope, m.motor.pwm_slope) < 0.01,
        "{}",
        id.pwm_slope
    );
    assert!(rel(id.kappa, m.motor.kappa) < 0.02, "{}", id.kappa);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn fits_recover_known_coefficients() {
    // a line plus a wiggle (+, −, −, +) orthogonal to 1 and x: least squares returns a, b exactly
    // and the wiggle as the residual
    let x: Vec<f64> = (0..40).map(|i| 500.0 + 40.0 * i as f64).collect();
    let y: Vec<f64> = x
        .iter()
        .enumerate()
        .map(|(i, x)| -60.0 + 0.15 * x + [0.3, -0.3, -0.3, 0.3][i % 4])
        .collect();
    let (a, b, r) = identify::fit_line(&x, &y);
    assert!(
        (b - 0.15).abs() < 1e-12 && (a + 60.0).abs() < 1e-9,
        "a {a} b {b}"
    );
    let rr = experiments::rms(&r);
    assert!((rr - 0.3).abs() < 1e-9, "residual RMS {rr}");
    let t: Vec<f64> = x.iter().map(|x| 3.3e-8 * x * x).collect();
    let (k, res) = identify::fit_quadratic(&x, &t);
    assert!(((k - 3.3e-8) / 3.3e-8).abs() < 1e-12 && experiments::rms(&res) < 1e-15);
    // golden-section search on a known bowl in log ρ
    let (best, ev) = attitude::search_rho(|r| (r.log10() + 2.3).powi(2), 1e-4, 1.0, 0.001);
    assert!((best.log10() + 2.3).abs() < 0.002, "{best}");
    assert!(ev.len() > 10 && ev.len() < 40);
}

#[test]
fn rho_search_ends_at_the_grid_minimum() {
    let profile = Profile::course();
    let cfg = quad_config::StackConfig::defaults();
    let recs: Vec<_> = (0..2)
        .map(|s| attitude::record_rig(&profile, &cfg, 40 + s, 16.0))
        .collect();
    for uncal in [false, true] {
        let f = |r: f64| attitude::objective(&cfg, &recs, r, uncal);
        let (lo, hi) = (3e-4, 0.3);
        let (best, _) = attitude::search_rho(f, lo, hi, 0.01);
        let n = 31;
        let step = (hi / lo).log10() / (n - 1) as f64;
        let grid: Vec<(f64, f64)> = (0..n)
            .map(|i| 10f64.powf(lo.log10() + step * i as f64))
            .map(|r| (r, f(r)))
            .collect();
        let (g_best, g_min) =
            grid.iter()
                .cloned()
                .fold((0.0, f64::INFINITY), |m, g| if g.1 < m.1 { g } else { m });
        let f_best = f(best);
        assert!(
            f_best <= g_min + 1e-9,
            "uncal {uncal}: search {best} ({f_best}) vs grid {g_best} ({g_min})"
        );
        assert!(
            (best.log10() - g_best.log10()).abs() <= 1.5 * step,
            "uncal {uncal}: {best} vs {g_best}"
        );
        // not at a bound: a real trade-off on this rig
        assert!(best > lo * 1.2 && best < hi / 1.2, "{best}");
        // and the write-up's extremes are worse than the optimum
        assert!(f(0.05) > 1.5 * f_best, "ρ=0.05 {} vs {f_best}", f(0.05));
    }
}

#[test]
fn vehicle_toml_keys_are_replaced_keeping_comments() {
    let base = quad_config::DEFAULT_VEHICLE;
    let out = identify::set_keys(
        base,
        &[("kappa", "4.1e-8".into()), ("pwm_slope", "0.15".into())],
    )
    .unwrap();
    assert!(out.contains("kappa = 4.1e-8") && out.contains("# N / (rad/s)^2"));
    assert_eq!(base.lines().count(), out.lines().count());
    assert!(out.contains("mass = 0.032                  # kg (scale)"));
    let v: quad_config::Vehicle = quad_config::parse_toml(&out, "t").unwrap();
    assert_eq!((v.kappa, v.pwm_slope), (4.1e-8, 0.15));
    assert!(identify::set_keys(base, &[("kapa", "1".into())]).is_err());
}

#[test]
fn identification_recovers_the_motor_lag_of_the_mismatch_and_indoor_vehicles_within_ten_percent() {
    for name in ["mismatch", "indoor"] {
        let p = Profile::named(name).unwrap();
        let id = identify::identify(&p, 0.032, 9.81, 3, true);
        // the truth to compare with: the lags of the vehicle of seed 3 (its motor spread drawn)
        let truth = plant::Plant::new(
            p.clone(),
            plant::PlantOptions {
                seed: 3,
                noise: true,
                rig: plant::Rig::Stand,
            },
        );
        let tau = truth.imperfections().tau;
        let up = tau.iter().map(|t| t[0]).sum::<f64>() / 4.0;
        let down = tau.iter().map(|t| t[1]).sum::<f64>() / 4.0;
        let rel = |x: f64, t: f64| ((x - t) / t).abs();
        assert!(
            rel(id.motor_tau_up, up) < 0.1,
            "{name}: τ up {}",
            id.motor_tau_up
        );
        assert!(
            rel(id.motor_tau_down, down) < 0.1,
            "{name}: τ down {}",
            id.motor_tau_down
        );
        assert!(
            rel(id.supply_v, p.battery.nominal_v) < 0.005,
            "{name}: {}",
            id.supply_v
        );
    }
}

#[test]
fn the_lag_fit_recovers_a_known_time_constant() {
    let tau = 0.042;
    let y: Vec<f64> = (0..300)
        .map(|k| 1800.0 + (900.0 - 1800.0) * (-(k as f64 * ipc_types::TICK_S) / tau).exp())
        .collect();
    let got = identify::fit_lag(&y, 900.0, 1800.0);
    assert!((got / tau - 1.0).abs() < 1e-9, "{got}");
}
