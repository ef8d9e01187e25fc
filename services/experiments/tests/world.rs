//! Our stack against model error and a world that fights back, in the harness: a config off the
//! vehicle by ±20 % in mass or κ (nothing re-identified) holds the hover at the commanded height;
//! so does a steady wind with a centre-of-mass offset.

use experiments::robustness::{fly, Cell};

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
    let out = fly(&truth, &base, &cells, &[1, 2, 3], run_s, false).unwrap();
    for o in &out {
        for e in &o.runs {
            assert!(e.full(run_s), "{:?} seed {}: {e:?}", o.cell, e.seed);
            assert!(e.max_dist < 1.0, "{:?} seed {}: {e:?}", o.cell, e.seed);
        }
    }
}
