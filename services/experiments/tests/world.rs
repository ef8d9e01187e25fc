//! Our stack against model error and a world that fights back, in the harness: a config off the
//! vehicle by ±20 % in mass or κ (nothing re-identified) holds the hover at the commanded height;
//! so does a steady wind with a centre-of-mass offset.

use experiments::robustness::{fly, Cell};
use experiments::shard::Backend;

#[test]
fn twenty_percent_of_mass_or_kappa_error_and_a_wind_with_a_com_offset_are_held() {
    let truth = plant::Profile::named("course").unwrap();
    let base = quad_config::StackConfig::defaults();
    let cell = |m: f64, k: f64, w: f64, c: f64| Cell {
        mass_err: m,
        kappa_err: k,
        wind: w,
        com: c,
    };
    let cells = [
        cell(0.2, 0.0, 0.0, 0.0),
        cell(-0.2, 0.0, 0.0, 0.0),
        cell(0.0, 0.2, 0.0, 0.0),
        cell(0.0, -0.2, 0.0, 0.0),
        cell(0.0, 0.0, 1.0, 0.006),
    ];
    let run_s = 90.0;
    let out = fly(
        &truth,
        &base,
        &cells,
        &[1, 2, 3],
        run_s,
        &Backend::Local,
        false,
    )
    .unwrap();
    for o in &out {
        for e in &o.runs {
            assert!(e.full(run_s), "{:?} seed {}: {e:?}", o.cell, e.seed);
            assert!(e.max_dist < 1.0, "{:?} seed {}: {e:?}", o.cell, e.seed);
        }
    }
}

/// A scratch folder of this test process.
fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("exp-world-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn identified_mismatch_and_indoor_vehicles_hover_and_the_slow_motors_step_settles() {
    use experiments::{control, hover, identify, Ctx};
    let shipped = quad_config::StackConfig::default_dir();
    for name in ["mismatch", "indoor"] {
        let dir = tmp(name);
        let ctx = Ctx {
            out_dir: dir.clone(),
            vehicle: name.into(),
            config_dir: shipped.clone(),
            gains: None,
            quick: true,
            seed: 3,
            backend: Backend::Local,
        };
        identify::run(&ctx).unwrap();
        std::fs::copy(shipped.join("gains.toml"), dir.join("gains.toml")).unwrap();
        let cfg = quad_config::StackConfig::load_dir(&dir).unwrap();
        let profile = plant::Profile::named(name).unwrap();
        let e = hover::sweep(
            &profile,
            &hover::ours(&cfg),
            &[1, 2],
            60.0,
            &Backend::Local,
            false,
        )
        .unwrap();
        for x in &e {
            assert!(x.full(60.0), "{name}: {x:?}");
        }
        if name == "mismatch" {
            // the identified lag (50-60 ms) answers as the mixer's 25 ms target through its
            // compensation, which leaves the cascade its phase margin: the tuned time
            // constants fly, and the 30° step settles
            assert_eq!(
                cfg.attitude_gains().scale,
                1.0,
                "{:?}",
                cfg.attitude_gains()
            );
            let step = control::step_config(&cfg, 30.0).unwrap();
            for seed in [1, 2, 3] {
                let (recs, _) =
                    control::fly_step(&profile, &step, vec![], seed, control::STEP_HOLD_S);
                let m = control::metrics(&recs, 30.0);
                assert!(m.overshoot_pct <= 30.0, "seed {seed}: {m:?}");
                assert!(m.settling_s.is_some_and(|t| t <= 1.0), "seed {seed}: {m:?}");
            }
        }
    }
}
