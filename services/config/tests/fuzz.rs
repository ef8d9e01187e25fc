//! Bounded fuzz of config parsing: mutations of the shipped TOML (deleted, duplicated and
//! swapped lines, random bytes, truncation, odd values) and random `--set` overrides never
//! panic; every error names its origin; whatever parses and passes `check()` is finite where it
//! must be. Seeded (ChaCha8): a failure prints its seed and case.

use quad_config::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const CASES: usize = 1500;

const VALUES: [&str; 14] = [
    "nan",
    "inf",
    "-inf",
    "-1",
    "0",
    "1e308",
    "-0.0",
    "\"x\"",
    "[]",
    "[1, 2]",
    "{}",
    "true",
    "18446744073709551616",
    "1979-05-27",
];

fn mutate(rng: &mut ChaCha8Rng, text: &str) -> String {
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    for _ in 0..rng.random_range(1..4) {
        let n = lines.len();
        if n == 0 {
            break;
        }
        let i = rng.random_range(0..n);
        match rng.random_range(0..7) {
            0 => {
                lines.remove(i);
            }
            1 => {
                let l = lines[i].clone();
                lines.insert(i, l);
            }
            2 => lines.swap(i, rng.random_range(0..n)),
            3 => {
                // a value replaced by something odd
                if let Some((k, _)) = lines[i].split_once('=') {
                    lines[i] = format!("{k}= {}", VALUES[rng.random_range(0..VALUES.len())]);
                }
            }
            4 => {
                // random bytes in a line (kept UTF-8: the loader reads text)
                let mut b = lines[i].clone().into_bytes();
                let j = rng.random_range(0..=b.len());
                b.insert(j, rng.random_range(0x20..0x7f));
                lines[i] = String::from_utf8_lossy(&b).into_owned();
            }
            5 => lines[i] = format!("[{}]", lines[i]),
            _ => lines.truncate(i),
        }
    }
    let mut s = lines.join("\n");
    if rng.random_bool(0.1) {
        let cut = rng.random_range(0..=s.len());
        s = String::from_utf8_lossy(&s.as_bytes()[..cut]).into_owned();
    }
    s
}

fn positive(x: f64) -> bool {
    x.is_finite() && x > 0.0
}

#[test]
fn mutated_config_files_parse_or_fail_with_their_name() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let (mut ok, mut err) = (0, 0);
    for case in 0..CASES {
        let vehicle = mutate(&mut rng, DEFAULT_VEHICLE);
        let gains = mutate(&mut rng, DEFAULT_GAINS);
        let what = format!("seed 11 case {case}");
        let r = std::panic::catch_unwind(|| {
            let v = parse_toml::<Vehicle>(&vehicle, "fuzz/vehicle.toml");
            let g = parse_toml::<Gains>(&gains, "fuzz/gains.toml");
            (v, g)
        });
        let Ok((v, g)) = r else {
            panic!("{what}: parsing panicked on\n{vehicle}\n---\n{gains}");
        };
        for (r, name) in [
            (v.as_ref().err(), "fuzz/vehicle.toml"),
            (g.as_ref().err(), "fuzz/gains.toml"),
        ] {
            if let Some(e) = r {
                assert!(e.to_string().contains(name), "{what}: `{e}` names no file");
            }
        }
        match (v, g) {
            (Ok(vehicle), Ok(gains)) => {
                let c = StackConfig { vehicle, gains };
                if c.check().is_ok() {
                    ok += 1;
                    assert!(
                        positive(c.vehicle.mass) && positive(c.vehicle.kappa),
                        "{what}"
                    );
                    assert!(c.vehicle.inertia.iter().all(|i| positive(*i)), "{what}");
                    assert!(
                        (0.0..=1.0).contains(&c.gains.attitude_estimator.rho),
                        "{what}"
                    );
                } else {
                    err += 1;
                }
            }
            _ => err += 1,
        }
    }
    // both outcomes are exercised
    assert!(ok > 10 && err > CASES / 2, "{ok} accepted, {err} refused");
}

#[test]
fn random_overrides_never_panic_and_name_the_key() {
    let base = StackConfig::defaults();
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let keys = [
        "attitude_estimator.rho",
        "vehicle.mass",
        "vehicle.inertia",
        "mission.hover_s",
        "mission.attitude_steps",
        "gains.mixer.hold_s",
        "calibration.window",
        "nosuch.key",
        "vehicle",
        "",
        ".",
        "mixer..hold_s",
        "a.b.c.d",
    ];
    let (mut ok, mut err) = (0, 0);
    for case in 0..CASES {
        let k = keys[rng.random_range(0..keys.len())];
        let v = if rng.random_bool(0.7) {
            VALUES[rng.random_range(0..VALUES.len())].to_string()
        } else {
            let n = rng.random_range(0..12);
            (0..n)
                .map(|_| rng.random_range(0x20u8..0x7f) as char)
                .collect()
        };
        let set = if rng.random_bool(0.95) {
            format!("{k}={v}")
        } else {
            v.clone()
        };
        let what = format!("seed 12 case {case}: `{set}`");
        let r = std::panic::catch_unwind(|| base.with_overrides(std::slice::from_ref(&set)));
        match r {
            Err(_) => panic!("{what}: with_overrides panicked"),
            Ok(Ok(c)) => {
                ok += 1;
                c.check()
                    .unwrap_or_else(|e| panic!("{what}: accepted but fails check: {e}"));
            }
            Ok(Err(e)) => {
                err += 1;
                let e = format!("{e:#}");
                assert!(
                    e.contains("override") || e.contains("key"),
                    "{what}: `{e}` does not say which override or key"
                );
            }
        }
    }
    assert!(ok > 10 && err > 10, "{ok} accepted, {err} refused");
}
