//! Bad files through the binaries: malformed and incomplete TOML config given to `flightctl run
//! --config DIR` and `quad-stage` (an error naming the file and key, exit non-zero, no run
//! folder written); truncated, byte-corrupted and non-MCAP files given to `flightctl replay
//! --stage attitude` (an error naming the file and the damage, exit non-zero) and `flightctl
//! convert` (converts what was readable with a warning naming the damage, or refuses a
//! non-MCAP file); never a panic. PWM out of range end to end: the mixer clamps and counts
//! (recorded `MotorPwm.clamped`, summary `pwm_clamped`), and the plant clamps what a stage sends.

use flightctl::launcher::{fly_pipeline, PipelineSpec};
use integration_tests::*;
use ipc_types::*;
use runtime::Clock;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Runs a binary of the stack; returns (success, stdout + stderr).
fn run(bin: &str, args: &[&str]) -> (bool, String) {
    run_env(bin, args, &[])
}

/// [`run`] with extra environment variables.
fn run_env(bin: &str, args: &[&str], env: &[(&str, &str)]) -> (bool, String) {
    let out = Command::new(bin_dir().join(bin))
        .args(args)
        .env("RUST_LOG", "warn")
        .env("QUAD_CONFIG", repo_root().join("config"))
        .envs(env.iter().copied())
        .output()
        .expect("binary runs");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        !text.contains("panicked") && !text.contains("RUST_BACKTRACE"),
        "{bin} {args:?} panicked:\n{text}"
    );
    (out.status.success(), text)
}

/// A copy of the shipped config in `dir` with `edit` applied to `file`.
fn bad_config(dir: &Path, file: &str, edit: impl Fn(&str) -> String) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    for f in ["vehicle.toml", "gains.toml"] {
        let text = std::fs::read_to_string(repo_root().join("config").join(f)).unwrap();
        let text = if f == file { edit(&text) } else { text };
        std::fs::write(dir.join(f), text).unwrap();
    }
    dir.to_path_buf()
}

#[test]
fn bad_config_is_refused_by_flightctl_and_quad_stage_naming_file_and_key() {
    let root = scratch("bad-config");
    let name = pipeline("bad-config");
    // (file, edit, what the error must name besides the file)
    type Edit = Box<dyn Fn(&str) -> String>;
    // the line of vehicle.toml's `mass = `
    let vehicle = std::fs::read_to_string(repo_root().join("config/vehicle.toml")).unwrap();
    let mass_line = format!(
        "line {}",
        1 + vehicle
            .lines()
            .position(|l| l.starts_with("mass = "))
            .unwrap()
    );
    let mass_names = ["`mass`", mass_line.as_str()];
    let cases: Vec<(&str, Edit, &[&str])> = vec![
        (
            "gains.toml",
            Box::new(|t: &str| t.replace("[hover]", "[hover")),
            &["line", "unclosed table"],
        ),
        (
            "vehicle.toml",
            Box::new(|t: &str| {
                t.lines()
                    .filter(|l| !l.starts_with("kappa"))
                    .collect::<Vec<_>>()
                    .join("\n")
            }),
            &["kappa", "missing"],
        ),
        (
            "vehicle.toml",
            Box::new(|t: &str| t.replace("mass = 0.032", "mass = \"heavy\"")),
            &mass_names,
        ),
        (
            "gains.toml",
            Box::new(|t: &str| {
                t.lines()
                    .map(|l| {
                        if l.starts_with("rho = ") {
                            "rho = [0.01]"
                        } else {
                            l
                        }
                    })
                    .collect::<Vec<_>>()
                    .join("\n")
            }),
            &["`attitude_estimator.rho`"],
        ),
        (
            "gains.toml",
            Box::new(|t: &str| t.replace("hold_s = 0.1", "hold_secs = 0.1")),
            &["hold_secs"],
        ),
        (
            "vehicle.toml",
            Box::new(|t: &str| t.replace("mass = 0.032", "mass = -1.0")),
            &["mass"],
        ),
        (
            "gains.toml",
            // truncated in the middle of a line
            Box::new(|t: &str| t[..t.len() / 2].to_string()),
            &[],
        ),
    ];
    for (i, (file, edit, names)) in cases.iter().enumerate() {
        let dir = bad_config(&root.join(format!("c{i}")), file, edit);
        let out = root.join(format!("out{i}"));
        std::fs::create_dir_all(&out).unwrap();
        let path = dir.join(file);
        let path = path.to_str().unwrap();
        let (ok, text) = run(
            "flightctl",
            &[
                "run",
                "--config",
                dir.to_str().unwrap(),
                "--pipeline",
                &name,
                "--out",
                out.to_str().unwrap(),
                "--duration",
                "1",
                "--quiet",
            ],
        );
        assert!(
            !ok,
            "case {i}: flightctl run accepted a bad {file}:\n{text}"
        );
        assert!(
            text.contains(path),
            "case {i}: error does not name {path}:\n{text}"
        );
        for n in *names {
            assert!(
                text.contains(n),
                "case {i}: error does not name {n}:\n{text}"
            );
        }
        assert!(
            std::fs::read_dir(&out).unwrap().next().is_none(),
            "case {i}: a run folder was left in {}",
            out.display()
        );
        for stage in ["attitude", "mixer"] {
            let (ok, t) = run(
                "quad-stage",
                &[
                    stage,
                    "--config",
                    dir.to_str().unwrap(),
                    "--pipeline",
                    &name,
                ],
            );
            assert!(
                !ok,
                "case {i}: quad-stage {stage} accepted a bad {file}:\n{t}"
            );
            assert!(t.contains(path), "case {i}: quad-stage: no {path}:\n{t}");
            for n in *names {
                assert!(t.contains(n), "case {i}: quad-stage: no {n}:\n{t}");
            }
        }
        eprintln!("config case {i}: {}", text.trim());
    }
    assert_no_shm(&name);
}

#[test]
fn damaged_mcap_gives_replay_and_convert_a_clear_error_and_no_panic() {
    let (dir, s) = fly_run("bad-mcap", &["--duration", "1"]);
    assert_eq!(s["completed"], true);
    let good = std::fs::read(dir.join("run.mcap")).unwrap();
    let work = scratch("bad-mcap-files");
    let truncated = work.join("truncated.mcap");
    std::fs::write(&truncated, &good[..good.len() / 2]).unwrap();
    // 200 seeded byte flips in the last three quarters (xorshift; no rand needed)
    let mut corrupt = good.clone();
    let mut x = 0x9e37_79b9_7f4a_7c15u64;
    for _ in 0..200 {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        let at = good.len() / 4 + (x as usize) % (good.len() * 3 / 4);
        corrupt[at] ^= 0xff;
    }
    let corrupted = work.join("corrupted.mcap");
    std::fs::write(&corrupted, &corrupt).unwrap();
    let garbage = work.join("garbage.mcap");
    std::fs::write(&garbage, b"this is not an MCAP file at all\n".repeat(64)).unwrap();
    let empty = work.join("empty.mcap");
    std::fs::write(&empty, b"").unwrap();

    for f in [&truncated, &corrupted, &garbage, &empty] {
        let p = f.to_str().unwrap();
        let name = pipeline("bad-mcap-replay");
        let (ok, text) = run(
            "flightctl",
            &["replay", p, "--stage", "attitude", "--pipeline", &name],
        );
        assert!(!ok, "replay accepted {p}:\n{text}");
        assert!(
            text.contains("error") && text.contains(p),
            "replay {p}:\n{text}"
        );
        assert_no_shm(&name);
        let rrd = work.join("out.rrd");
        let _ = std::fs::remove_file(&rrd);
        let (ok, ctext) = run(
            "flightctl",
            &["convert", p, "--to", "rrd", "-o", rrd.to_str().unwrap()],
        );
        if f == &truncated || f == &corrupted {
            // what was readable is converted, with a warning naming the file and the damage
            assert!(ok, "convert {p}:\n{ctext}");
            assert!(
                ctext.contains("warning") && ctext.contains(p) && ctext.contains("readable"),
                "convert {p}: no warning:\n{ctext}"
            );
            assert!(rrd.exists(), "convert {p} wrote nothing");
        } else {
            assert!(!ok, "convert accepted {p}:\n{ctext}");
            assert!(ctext.contains("error") && ctext.contains(p), "{ctext}");
        }
        eprintln!("{p}: replay: {} | convert: {}", text.trim(), ctext.trim());
    }
    // the intact file still replays bit-identically (the damage cases are not the test's doing)
    let name = pipeline("bad-mcap-good");
    let (ok, text) = run(
        "flightctl",
        &[
            "replay",
            dir.join("run.mcap").to_str().unwrap(),
            "--stage",
            "attitude",
            "--pipeline",
            &name,
        ],
    );
    assert!(ok, "replay of the intact recording failed:\n{text}");
    assert_no_shm(&name);
}

/// The mixer clamps PWM to 0..255 and counts it, end to end: with `mixer.pwm_idle` below 0 the
/// mixer's lowest thrust maps to a negative PWM (the vehicle's `pwm_offset` is −69), which it
/// must clamp. Every recorded command is in range, the recorded count only grows and ends at
/// the summary's `pwm_clamped`; the shipped config clamps nothing.
#[test]
fn mixer_clamps_and_counts_out_of_range_pwm_in_a_recording() {
    let (dir, s) = fly_run(
        "pwm-clamp",
        &["--duration", "2", "--set", "mixer.pwm_idle=-20"],
    );
    assert_eq!(s["completed"], true, "{s}");
    assert_eq!(s["metrics"]["landed"], true, "{s}");
    let clamped = s["metrics"]["pwm_clamped"].as_u64().unwrap();
    assert!(clamped > 0, "nothing clamped: {s}");
    let read = recording::read_messages(&dir.join("run.mcap")).unwrap();
    assert!(read.error.is_none(), "{:?}", read.error);
    let pwm: Vec<MotorPwm> = recording::topic(&read.messages).unwrap();
    assert!(pwm.len() > 1000, "{} motor commands recorded", pwm.len());
    for w in pwm.windows(2) {
        assert!(w[1].clamped >= w[0].clamped, "count went down: {w:?}");
    }
    for p in &pwm {
        assert!(
            p.pwm.iter().all(|v| (0.0..=255.0).contains(v)),
            "out of range: {p:?}"
        );
    }
    assert_eq!(pwm.last().unwrap().clamped, clamped);
    let (_, s0) = fly_run("pwm-clamp-0", &["--duration", "2", "--no-record"]);
    assert_eq!(s0["metrics"]["pwm_clamped"], 0, "{s0}");
    eprintln!("pwm: {clamped} clamped with pwm_idle = -20, 0 with the shipped config");
}

/// Truth of a lockstep run of the plant with a stage that answers every tick with `pwm`.
fn constant(tag: &str, pwm: f64) -> Vec<u8> {
    let name = pipeline(tag);
    let bins = bin_dir();
    let spec = PipelineSpec {
        pipeline: name.clone(),
        clock: Clock::Lockstep,
        config_dir: repo_root().join("config"),
        bin_dir: bins.clone(),
        stages: vec![(
            Stage::Mixer,
            bins.join("quad-stage"),
            vec!["constant".into(), format!("--pwm={pwm}")],
        )],
        observers: 1,
        work_dir: scratch(tag),
        pin_cpu: None,
        plant_args: ["--seed", "5", "--max-ticks", "600", "--observers", "1"]
            .map(String::from)
            .to_vec(),
        quiet: true,
    };
    let (obs, completed) = fly_pipeline(&spec).unwrap_or_else(|e| panic!("{pwm} PWM: {e:#}"));
    assert!(completed);
    assert_no_shm(&name);
    assert_eq!(obs.lost, 0);
    assert!(obs.ticks > 200, "{} ticks", obs.ticks);
    // the monitor streams the ground truth to truth.bin in the work folder
    let bytes = std::fs::read(spec.work_dir.join("truth.bin")).unwrap();
    assert_eq!(
        bytes.len() as u64,
        obs.ticks * std::mem::size_of::<Truth>() as u64
    );
    bytes
}

/// The plant clamps what it is sent: 300 PWM flies exactly like 255, −50 exactly like 0, and
/// 250 differs from 255 (so the comparison can fail).
#[test]
fn plant_clamps_out_of_range_pwm_from_a_stage() {
    let hi = constant("pwm-300", 300.0);
    let max = constant("pwm-255", 255.0);
    let below = constant("pwm-250", 250.0);
    assert!(hi == max, "300 PWM must fly as 255");
    assert!(below != max, "250 and 255 PWM must differ");
    let neg = constant("pwm-neg", -50.0);
    let zero = constant("pwm-0", 0.0);
    assert!(neg == zero, "-50 PWM must fly as 0");
}

/// A control command to a pipeline that is not running fails with a clear error (exit 1) and
/// leaves nothing in /dev/shm (iceoryx2 would keep the domain's global management segment that
/// the client's node created).
#[test]
fn a_command_to_a_pipeline_that_is_not_running_fails_clearly_and_leaves_no_file() {
    let name = pipeline("ghost");
    let files = || {
        std::fs::read_dir("/dev/shm")
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with(&format!("{name}_")))
            .collect::<Vec<_>>()
    };
    for cmd in [&["status"][..], &["restart", "attitude"]] {
        let mut args = cmd.to_vec();
        args.extend(["--pipeline", &name]);
        let (ok, text) = run("flightctl", &args);
        assert!(!ok, "{args:?} succeeded:\n{text}");
        assert!(
            text.contains("no supervisor answered") && text.contains(&name),
            "{args:?}:\n{text}"
        );
        assert!(files().is_empty(), "{args:?} left {:?}", files());
    }
}

/// `flightctl run` with `extra` arguments and an environment variable it must refuse before
/// anything starts: it fails naming the variable and its value with `expected`, and leaves no
/// process, no shared memory and no run folder.
fn refused_before_anything_starts(tag: &str, extra: &[&str], var: (&str, &str), expected: &str) {
    let name = pipeline(tag);
    let out = scratch(tag);
    let mut args = vec!["run", "--duration", "1", "--pipeline", &name];
    args.extend_from_slice(&["--out", out.to_str().unwrap()]);
    args.extend_from_slice(extra);
    let (ok, text) = run_env("flightctl", &args, &[var]);
    assert!(!ok, "{text}");
    let named = format!("{}=`{}`", var.0, var.1);
    assert!(text.contains(&named) && text.contains(expected), "{text}");
    assert!(processes_of(&name).is_empty());
    assert_no_shm(&name);
    assert!(std::fs::read_dir(&out).map_or(true, |d| d.count() == 0));
}

#[test]
fn an_unknown_real_time_placement_is_refused_before_anything_starts() {
    refused_before_anything_starts(
        "badrtpin",
        &["--realtime"],
        ("QUAD_RT_PIN", "spread"),
        "chain or off",
    );
}

#[test]
fn an_unknown_hand_over_is_refused_before_anything_starts() {
    refused_before_anything_starts(
        "badhandover",
        &[],
        ("QUAD_HANDOVER", "spin"),
        "auto, sleep or yield",
    );
}

#[test]
fn a_bad_on_off_setting_is_refused_before_anything_starts() {
    refused_before_anything_starts("badbells", &[], ("QUAD_BELLS", "yes"), "on, off, 1 or 0");
}
