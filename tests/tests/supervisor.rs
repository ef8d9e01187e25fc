//! The supervisor: restart each stage mid-hover, kill -9 a stage, refuse a stage built against
//! another message layout.

use integration_tests::*;
use std::process::Command;

fn start(tag: &str, duration: &str) -> (String, std::path::PathBuf, Flight) {
    start_run(tag, &["--duration", duration, "--no-record"])
}

#[test]
fn restarting_each_stage_mid_hover_keeps_flying() {
    // 120 s of hover: a lockstep run goes at 20-55x real time, and the five restarts with
    // their status polls must all happen before it lands (30 s was sometimes over first)
    let (name, out, mut child) = start("restart-each", "120");
    wait_tick(&name, 2500); // airborne, hovering
    let mut t = tick(&name);
    for stage in ["sensors", "attitude", "heightflow", "controller", "mixer"] {
        flightctl(&["restart", stage, "--pipeline", &name]); // bounded, fails on an error
                                                             // the pipeline moves on: the new instance took over
        t += 500;
        wait_tick(&name, t);
    }
    assert!(child.wait().unwrap().success());
    let s = summary(&run_dir(&out));
    assert_eq!(
        s["restarts"].as_array().unwrap().len(),
        5,
        "{}",
        s["restarts"]
    );
    assert_eq!(s["metrics"]["collision"], false);
    assert_eq!(s["metrics"]["crash"], false);
    assert_eq!(s["metrics"]["landed"], true);
    assert!(s["metrics"]["max_horizontal_m"].as_f64().unwrap() < 0.5);
    assert_no_shm(&name);
}

#[test]
fn a_killed_stage_is_restarted_and_the_vehicle_keeps_hovering() {
    let (name, out, mut child) = start("kill-stage", "60");
    wait_tick(&name, 2500);
    let st = status(&name).unwrap();
    let pid = st["processes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["stage"] == "controller")
        .unwrap()["pid"]
        .as_i64()
        .unwrap();
    unsafe { libc::kill(pid as i32, libc::SIGKILL) };
    let t = tick(&name);
    wait_tick(&name, t + 500);
    let st = status(&name).unwrap();
    let ctl = st["processes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["stage"] == "controller")
        .unwrap()
        .clone();
    assert_ne!(ctl["pid"].as_i64().unwrap(), pid, "a new instance runs");
    assert_eq!(ctl["restarts"], 1);
    assert!(child.wait().unwrap().success());
    let s = summary(&run_dir(&out));
    assert!(
        s["restarts"][0][2].as_str().unwrap().contains("SIGKILL"),
        "{}",
        s["restarts"]
    );
    assert_eq!(s["metrics"]["collision"], false);
    assert_eq!(s["metrics"]["landed"], true);
    assert_no_shm(&name);
}

#[test]
fn a_stage_built_against_another_message_version_is_refused() {
    let (name, _out, mut child) = start("stale", "30");
    wait_tick(&name, 100);
    let out = Command::new(bin_dir().join("stale-stage"))
        .arg(&name)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(3), "{err}");
    assert!(err.contains("quad/imu"), "names the topic: {err}");
    assert!(
        err.contains("quad.ImuCal.v0") && err.contains("quad.ImuCal.v1"),
        "names both versions: {err}"
    );
    // the pipeline is not disturbed: it keeps flying until stopped
    let t = tick(&name);
    wait_tick(&name, t + 200);
    let r = Command::new(bin_dir().join("flightctl"))
        .args(["stop", "--pipeline", &name])
        .output()
        .unwrap();
    assert!(r.status.success());
    let _ = child.wait().unwrap();
    assert_no_shm(&name);
}

fn pid_of_stage(name: &str, stage: &str) -> i32 {
    let st = status(name).expect("status");
    st["processes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["stage"] == stage)
        .unwrap()["pid"]
        .as_i64()
        .unwrap() as i32
}

#[test]
fn real_time_kill_9_of_attitude_then_controller_keeps_hovering() {
    let out = scratch("rt-kill");
    let name = pipeline("rtkill");
    let mut child = spawn_flightctl(&[
        "run",
        "--realtime",
        "--duration",
        "12",
        "--pipeline",
        &name,
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ]);
    wait_supervisor(&out);
    wait_tick(&name, 3000); // 6 s: hovering
    unsafe { libc::kill(pid_of_stage(&name, "attitude"), libc::SIGKILL) };
    wait_tick(&name, 4000);
    unsafe { libc::kill(pid_of_stage(&name, "controller"), libc::SIGKILL) };
    assert!(child.wait().unwrap().success());
    let dir = run_dir(&out);
    let s = summary(&dir);
    let m = &s["metrics"];
    assert_eq!(m["collision"], false, "{m}");
    assert_eq!(m["crash"], false, "{m}");
    assert!(m["max_tilt_deg"].as_f64().unwrap() < 15.0, "{m}");
    assert_eq!(m["landed"], true);
    let r = s["restarts"].as_array().unwrap();
    assert_eq!(r.len(), 2, "{r:?}");
    assert_eq!(r[0][0], "attitude");
    assert_eq!(r[1][0], "controller");
    assert!(s["late_commands"].as_u64().is_some() && s["missed_commands"].as_u64().is_some());
    // the lifecycle topic (as recorded) shows the exits and restarts
    let read = recording::read_messages(&dir.join("run.mcap")).unwrap();
    // the restarted estimator resumed after its predecessor's last output and caught up from
    // the topic's history: no tick estimated twice (and, within the 128-tick history, none
    // skipped)
    let ticks: Vec<u64> = recording::topic::<ipc_types::AttitudeEst>(&read.messages)
        .unwrap()
        .iter()
        .map(|a| a.header.tick)
        .collect();
    assert!(
        ticks.windows(2).all(|w| w[1] > w[0]),
        "attitude ticks strictly increase"
    );
    let skipped: u64 = ticks.windows(2).map(|w| w[1] - w[0] - 1).sum();
    eprintln!("attitude ticks skipped across the restart: {skipped}");
    let events: Vec<ipc_types::StageStatus> = recording::topic(&read.messages).unwrap();
    for stage in [ipc_types::Stage::Attitude, ipc_types::Stage::Controller] {
        for ev in [ipc_types::lifecycle::EXIT, ipc_types::lifecycle::RESTART] {
            assert!(
                events
                    .iter()
                    .any(|e| e.stage == stage as u64 && e.event == ev),
                "lifecycle shows {} {}",
                stage.name(),
                ipc_types::lifecycle::NAMES[ev as usize]
            );
        }
    }
    assert_no_shm(&name);
}
