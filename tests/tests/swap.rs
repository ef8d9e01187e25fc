//! Hot swap: a new instance of a stage starts beside the old one, takes its state from the old
//! one's last output, shadows it until in step, and takes over at a defined tick; the mixer's
//! failsafe when commands go stale in real time.

use integration_tests::*;
use std::process::Command;
use std::time::Duration;

fn start(tag: &str, extra: &[&str]) -> (String, std::path::PathBuf, Flight) {
    // lockstep runs go at ~15-20x real time: start_run polls only once the supervisor answers
    start_run(tag, extra)
}

fn swap(name: &str, stage: &str, extra: &[&str]) -> String {
    let mut args = vec!["swap", stage, "--pipeline", name];
    args.extend_from_slice(extra);
    flightctl(&args)
}

#[test]
fn swapping_each_stage_with_the_same_binary_leaves_the_trajectory_bit_identical() {
    let (name, out, mut child) = start(
        "swap-each",
        &["--duration", "120", "--seed", "4", "--no-record"],
    );
    wait_tick(&name, 2000); // taking off
    for stage in ["sensors", "attitude", "heightflow", "controller", "mixer"] {
        let said = swap(&name, stage, &[]);
        assert!(said.contains("swapped at tick"), "{said}");
    }
    assert!(child.wait().unwrap().success());
    let dir = run_dir(&out);
    let s = summary(&dir);
    assert_eq!(s["completed"], true);
    assert_eq!(s["metrics"]["landed"], true);
    let swaps = s["swaps"].as_array().unwrap();
    assert_eq!(swaps.len(), 5, "{swaps:?}");
    let mut last = 0;
    for w in swaps {
        let t = w["tick"].as_u64().unwrap();
        assert!(t > last, "hand-over ticks increase: {swaps:?}");
        last = t;
        // the shadow's outputs equalled the old instance's, tick by tick
        assert_shadow_in_step(w);
        assert_ne!(w["old_pid"], w["new_pid"]);
    }
    assert!(s["restarts"].as_array().unwrap().is_empty());
    // the same mission in the in-process harness, without any swap
    let reference = out.join("reference-truth.bin");
    flightctl(&[
        "sim",
        "--duration",
        "120",
        "--seed",
        "4",
        "--truth-out",
        reference.to_str().unwrap(),
    ]);
    let a = std::fs::read(dir.join("truth.bin")).unwrap();
    let b = std::fs::read(&reference).unwrap();
    assert_eq!(a.len(), b.len(), "same number of ticks");
    assert!(a == b, "ground truth bit-identical to the unswapped run");
    assert_no_shm(&name);
}

#[test]
fn swapping_the_attitude_estimator_with_another_rho_takes_effect_at_the_swap_tick() {
    let (name, out, mut child) = start("swap-rho", &["--duration", "60"]);
    wait_tick(&name, 3000); // hovering
    let said = swap(
        &name,
        "attitude",
        &["--set", "attitude_estimator.rho=0.005"],
    );
    assert!(said.contains("swapped at tick"), "{said}");
    assert!(child.wait().unwrap().success());
    let dir = run_dir(&out);
    let s = summary(&dir);
    assert_eq!(s["metrics"]["collision"], false);
    assert_eq!(s["metrics"]["landed"], true);
    let h = s["swaps"][0]["tick"].as_u64().unwrap();
    assert_eq!(s["swaps"][0]["sets"][0], "attitude_estimator.rho=0.005");
    // the recording: the shipped ρ up to the tick before the hand-over, 0.005 from it on,
    // every tick exactly once
    let read = recording::read_messages(&dir.join("run.mcap")).unwrap();
    let att: Vec<ipc_types::AttitudeEst> = recording::topic(&read.messages).unwrap();
    assert!(att.len() > 10_000, "{} attitude samples", att.len());
    let shipped_rho = quad_config::StackConfig::defaults()
        .gains
        .attitude_estimator
        .rho;
    for w in att.windows(2) {
        assert_eq!(
            w[1].header.tick,
            w[0].header.tick + 1,
            "no tick lost or repeated"
        );
    }
    for a in &att {
        let want = if a.header.tick < h {
            shipped_rho
        } else {
            0.005
        };
        assert_eq!(a.rho, want, "tick {} (hand-over at {h})", a.header.tick);
    }
    // the lifecycle topic shows the shadow getting in step and the hand-over
    let events: Vec<ipc_types::StageStatus> = recording::topic(&read.messages).unwrap();
    for ev in [ipc_types::lifecycle::SWAP_READY, ipc_types::lifecycle::SWAP] {
        assert!(
            events
                .iter()
                .any(|e| e.stage == ipc_types::Stage::Attitude as u64 && e.event == ev),
            "lifecycle shows {}",
            ipc_types::lifecycle::NAMES[ev as usize]
        );
    }
    assert_no_shm(&name);
}

#[test]
fn a_swap_to_a_missing_binary_or_bad_override_is_refused_and_the_run_goes_on() {
    let (name, out, mut child) = start("swap-bad", &["--duration", "60", "--no-record"]);
    wait_tick(&name, 500);
    let run = |args: &[&str]| {
        Command::new(bin_dir().join("flightctl"))
            .args(args)
            .output()
            .unwrap()
    };
    let r = run(&[
        "swap",
        "attitude",
        "--pipeline",
        &name,
        "--bin",
        "/nonexistent/quad-stage",
    ]);
    assert!(!r.status.success());
    assert!(String::from_utf8_lossy(&r.stderr).contains("/nonexistent"));
    let r = run(&[
        "swap",
        "attitude",
        "--pipeline",
        &name,
        "--set",
        "attitude_estimator.rho=x",
    ]);
    assert!(!r.status.success());
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(err.contains("attitude_estimator.rho"), "{err}");
    let r = run(&["swap", "plant", "--pipeline", &name]);
    assert!(!r.status.success());
    assert!(child.wait().unwrap().success());
    let s = summary(&run_dir(&out));
    assert!(s["swaps"].as_array().unwrap().is_empty());
    assert_eq!(s["metrics"]["landed"], true);
    assert_no_shm(&name);
}

#[test]
fn real_time_stale_commands_make_the_mixer_level_out_and_descend_then_recover() {
    let (name, out, mut child) = start("failsafe", &["--realtime", "--duration", "8"]);
    wait_tick(&name, 2500); // 5 s: hovering at the take-off height
    let ctl = status(&name).unwrap()["processes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["stage"] == "controller")
        .unwrap()["pid"]
        .as_i64()
        .unwrap() as i32;
    // the controller freezes (alive, so not restarted) for 0.6 s: commands go stale
    unsafe { libc::kill(ctl, libc::SIGSTOP) };
    std::thread::sleep(Duration::from_millis(600));
    unsafe { libc::kill(ctl, libc::SIGCONT) };
    assert!(child.wait().unwrap().success());
    let dir = run_dir(&out);
    let s = summary(&dir);
    let m = &s["metrics"];
    assert_eq!(m["collision"], false, "{m}");
    assert_eq!(m["crash"], false, "{m}");
    assert!(m["max_tilt_deg"].as_f64().unwrap() < 15.0, "{m}");
    assert_eq!(m["landed"], true, "control came back and landed: {m}");
    let read = recording::read_messages(&dir.join("run.mcap")).unwrap();
    let pwm: Vec<ipc_types::MotorPwm> = recording::topic(&read.messages).unwrap();
    let descending: Vec<&ipc_types::MotorPwm> = pwm
        .iter()
        .filter(|p| p.flags & ipc_types::motor_flags::DESCEND != 0)
        .collect();
    // 0.6 s frozen, hold 0.1 s: about 0.5 s of failsafe commands, one per plant tick
    assert!(
        (150..=300).contains(&descending.len()),
        "{} failsafe commands",
        descending.len()
    );
    assert!(!pwm
        .iter()
        .any(|p| p.flags & ipc_types::motor_flags::STOPPED != 0));
    let events: Vec<ipc_types::StageStatus> = recording::topic(&read.messages)
        .unwrap()
        .into_iter()
        .filter(|e: &ipc_types::StageStatus| e.event == ipc_types::lifecycle::FAILSAFE)
        .collect();
    let texts: Vec<String> = events.iter().map(|e| e.text()).collect();
    assert!(texts.iter().any(|t| t.starts_with("Descend")), "{texts:?}");
    assert!(texts.iter().any(|t| t.starts_with("Hold")), "{texts:?}");
    assert!(s["restarts"].as_array().unwrap().is_empty());
    assert_no_shm(&name);
}
