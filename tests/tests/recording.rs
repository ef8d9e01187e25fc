//! The recorder, checked by the tools the field uses: the `rerun` CLI and RrdReader from
//! rerun-sdk 0.36.3, the official Python `mcap` reader with mcap-ros2-support, the real viewer
//! (headless screenshot); replay of a stage bit for bit; zero loss; kill -9 of the recorder.

use integration_tests::*;
use ipc_types::*;
use std::path::PathBuf;
use std::process::Command;
use std::sync::OnceLock;
use std::time::{Duration, Instant};

/// The topics the chain publishes every tick (their names from ipc-types).
fn every_tick_topics() -> [&'static str; 8] {
    [
        RawImu::TOPIC.name,
        ImuCal::TOPIC.name,
        AttitudeEst::TOPIC.name,
        Setpoint::TOPIC.name,
        AttitudeCmd::TOPIC.name,
        ThrustMoments::TOPIC.name,
        MotorPwm::TOPIC.name,
        Truth::TOPIC.name,
    ]
}

/// The CPU-burning test runs alone: its two busy loops starve the lockstep runs of the tests
/// beside it. With them, a lockstep recorder of another pipeline now and then saw none of the
/// plant's topics for a whole run (its last 504 samples of each stage topic recorded, no truth),
/// in about one of three runs of this file: starved for more than 2 s, it was dropped by the
/// plant, which finished the flight and took its samples with it. The plant now waits for an
/// observer that is alive (RELIABILITY.md finding 20; `a_stalled_lockstep_recorder_...` below
/// reproduces the old failure with SIGSTOP); the lock stays so that the burners only slow
/// this one test.
static CPUS: std::sync::RwLock<()> = std::sync::RwLock::new(());

/// For every test but the CPU burner: runs beside the others.
fn cpus_shared() -> std::sync::RwLockReadGuard<'static, ()> {
    CPUS.read().unwrap_or_else(|e| e.into_inner())
}

/// One recorded 60 s lockstep hover shared by the tests of this file.
fn recorded_run() -> &'static (PathBuf, serde_json::Value) {
    static RUN: OnceLock<(PathBuf, serde_json::Value)> = OnceLock::new();
    RUN.get_or_init(|| fly_run("recording", &["--duration", "60", "--seed", "4"]))
}

#[test]
fn zero_loss_in_a_60s_lockstep_run_with_everything_recorded() {
    let _cpus = cpus_shared();
    let (dir, s) = recorded_run();
    assert_eq!(s["recording_samples_lost"], 0, "{s}");
    assert_eq!(s["monitor_samples_missed"], 0, "{s}");
    assert_eq!(s["recorder"]["lost_total"], 0);
    // every published sample is in the MCAP: per topic, the count equals the publisher's last
    // sequence number (one publisher instance per topic in this run)
    let read = recording::read_messages(&dir.join("run.mcap")).unwrap();
    assert!(read.error.is_none());
    for t in TOPICS
        .iter()
        .filter(|t| t.divider > 0 && t.name != TACHOMETER.name)
    {
        let msgs: Vec<_> = read.messages.iter().filter(|m| m.topic == t.name).collect();
        assert!(!msgs.is_empty(), "{} recorded", t.name);
        let last = msgs.last().unwrap();
        let seq = u64::from_le_bytes(last.data[4 + 24..4 + 32].try_into().unwrap());
        assert_eq!(
            msgs.len() as u64,
            seq,
            "{}: {} recorded, {} published",
            t.name,
            msgs.len(),
            seq
        );
    }
    let truth = read
        .messages
        .iter()
        .filter(|m| m.topic == TRUTH.name)
        .count();
    assert!(truth as f64 * TICK_S > 60.0);
}

#[test]
fn mcap_decodes_with_the_official_reader_and_converts_in_rerun() {
    let _cpus = cpus_shared();
    let (dir, _) = recorded_run();
    let rec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("recorder.json")).unwrap()).unwrap();
    let mut args: Vec<String> = vec![
        dir.join("run.mcap").display().to_string(),
        "--rerun-convert".into(),
        "--strict-cdr".into(),
    ];
    for (topic, n) in rec["counts"].as_object().unwrap() {
        args.push("--expect-count".into());
        args.push(format!("{topic}={n}"));
    }
    let a: Vec<&str> = args.iter().map(String::as_str).collect();
    let j = check("check_mcap.py", &a);
    assert!(
        j["quad/attitude"]["fields"]
            .as_array()
            .unwrap()
            .iter()
            .any(|f| f == "euler"),
        "{}",
        j["quad/attitude"]
    );
    assert!(j["/tf"]["count"].as_u64().unwrap() > 1000);
}

#[test]
fn rrd_verifies_and_holds_the_expected_entities() {
    let _cpus = cpus_shared();
    let (dir, s) = recorded_run();
    let rrd = dir.join("run.rrd");
    let ticks = s["metrics"]["ticks"].as_u64().unwrap();
    let all = format!("/topics/truth/position:{}", ticks - 1);
    let j = check(
        "check_rrd.py",
        &[
            rrd.to_str().unwrap(),
            "--verify",
            "--streamed",
            "--expect-entity",
            "/topics/attitude/euler[roll]:5000:-0.2:0.2",
            "--expect-entity",
            "/topics/height/height:1000:0:0.7",
            "--expect-entity",
            "/topics/motor_pwm/pwm:5000:0:255",
            "--expect-entity",
            &all,
            "--expect-entity",
            "/world/vehicle:500",
            "--expect-entity",
            "/world/estimate:500",
            "--expect-entity",
            "/world/room",
            "--expect-entity",
            "/world/trajectory:10",
            "--expect-entity",
            "/world/vehicle/thrust:500",
            "--expect-entity",
            "/lifecycle:2",
            "--expect-timeline",
            "sim_time:duration",
            "--expect-timeline",
            "tick:sequence",
        ],
    );
    // the true height reaches the take-off height
    let zmax = j["/topics/truth/position"]["series"][2]["max"]
        .as_f64()
        .unwrap();
    assert!((zmax - 0.5).abs() < 0.1, "{zmax}");
}

#[test]
fn the_viewer_renders_the_default_layout() {
    let _cpus = cpus_shared();
    let (dir, _) = recorded_run();
    let shot = dir.join("shot.png");
    check(
        "check_screenshot.py",
        &[
            shot.to_str().unwrap(),
            "--from-rrd",
            dir.join("run.rrd").to_str().unwrap(),
        ],
    );
}

#[test]
fn replaying_the_attitude_estimator_is_bit_identical_and_a_new_rho_diverges() {
    let _cpus = cpus_shared();
    let (dir, _) = recorded_run();
    let mcap = dir.join("run.mcap");
    for stage in [
        Stage::Sensors,
        Stage::Attitude,
        Stage::Heightflow,
        Stage::Controller,
        Stage::Mixer,
    ] {
        let r = flightctl::replay::replay_stage(&mcap, stage, &[]).unwrap();
        assert!(
            r.divergence.is_none(),
            "{:?}: {}",
            stage,
            r.divergence.unwrap()
        );
        assert!(r.compared > 1000);
    }
    let r = flightctl::replay::replay_stage(
        &mcap,
        Stage::Attitude,
        &["attitude_estimator.rho=0.02".into()],
    )
    .unwrap();
    let d = r.divergence.expect("another rho diverges");
    assert_eq!(d.topic, "quad/attitude");
    // and the CLI reports it (exit code 2) naming tick, field and values
    let out = Command::new(bin_dir().join("flightctl"))
        .args([
            "replay",
            mcap.to_str().unwrap(),
            "--stage",
            "attitude",
            "--set",
            "attitude_estimator.rho=0.02",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("diverges at tick") && text.contains("recorded") && text.contains("replayed"),
        "{text}"
    );
}

#[test]
fn convert_regenerates_a_valid_rrd() {
    let _cpus = cpus_shared();
    let (dir, _) = recorded_run();
    let out = dir.join("converted.rrd");
    flightctl(&[
        "convert",
        dir.join("run.mcap").to_str().unwrap(),
        "--to",
        "rrd",
        "--output",
        out.to_str().unwrap(),
    ]);
    check(
        "check_rrd.py",
        &[
            out.to_str().unwrap(),
            "--verify",
            "--expect-entity",
            "/topics/attitude/euler[pitch]:5000",
            "--expect-entity",
            "/world/vehicle:500",
        ],
    );
}

fn pid_of(pipeline: &str, exe: &str) -> Option<i32> {
    processes_of(pipeline)
        .into_iter()
        .find(|(_, e)| e == exe)
        .map(|(pid, _)| pid)
}

/// What a run whose recorder was killed once and restarted left: two segments, each readable on
/// its own (the official MCAP reader, `rerun rrd verify`), one restart of the recorder, the gap
/// between the segments measured, and `recording_samples_lost` counting every sample that
/// neither holds.
/// Returns the summary's `recording`.
fn check_segments(dir: &std::path::Path, s: &serde_json::Value) -> serde_json::Value {
    let r = s["restarts"].as_array().unwrap();
    assert_eq!(r.len(), 1, "{r:?}");
    assert_eq!(r[0][0], "recorder");
    let rec = s["recording"].clone();
    let segs = rec["segments"].as_array().expect("segments reported");
    assert_eq!(segs.len(), 2, "{rec}");
    assert_eq!(segs[1]["file"], "run.1.mcap");
    assert!(segs[1]["damaged"].is_null(), "{rec}");
    let gaps = rec["gaps"].as_array().unwrap();
    assert_eq!(gaps.len(), 1, "{rec}");
    let gap_s = gaps[0]["unrecorded_s"].as_f64().unwrap();
    // the kill loses the segment's unfinished chunk and the queue behind it, then the restart
    assert!(gap_s > 0.0 && gap_s < 5.0, "{rec}");
    let unrecorded = rec["unrecorded_total"].as_u64().unwrap();
    // every 500 Hz topic of the chain misses the gap's ticks (less the few a restarted
    // recorder still gets from the topics' history, which varies with the timing of the kill)
    let ticks = gap_s / TICK_S;
    for topic in every_tick_topics() {
        let n = rec["unrecorded"][topic].as_u64().unwrap_or(0);
        assert!(
            n as f64 >= 0.5 * ticks,
            "{topic}: {n} unrecorded over {ticks} ticks: {rec}"
        );
    }
    assert_eq!(s["recording_samples_lost"], unrecorded, "{s}");
    let last = segs[1]["last_tick"].as_u64().unwrap();
    assert!(
        last + 2 >= s["metrics"]["ticks"].as_u64().unwrap_or(last),
        "{s}"
    );
    let j = check("check_mcap.py", &[dir.join("run.1.mcap").to_str().unwrap()]);
    assert!(j["quad/truth"]["count"].as_u64().unwrap() > 400, "{j}");
    check(
        "check_rrd.py",
        &[
            dir.join("run.1.rrd").to_str().unwrap(),
            "--streamed",
            "--verify",
            "--expect-entity",
            "/topics/truth/position:200",
        ],
    );
    rec
}

#[test]
fn kill_9_of_the_recorder_restarts_it_into_the_next_segment() {
    let _cpus = cpus_shared();
    let (name, out, mut child, pid) =
        start_run_with_recorder("killrec", &["--realtime", "--duration", "4"]);
    std::thread::sleep(Duration::from_secs(4));
    unsafe { libc::kill(pid, libc::SIGKILL) };
    let st = child.wait().unwrap();
    assert!(
        st.success(),
        "the flight goes on while its recorder restarts"
    );
    let dir = run_dir(&out);
    assert_no_shm(&name);
    // the recorder ran ~4 s of real time: all but the last second must be there
    check_killed_recording(&dir, 3.5);
    let s = summary(&dir);
    check_segments(&dir, &s);
    // `convert` takes the segments as one run: one .rrd with the truth of both
    let whole = dir.join("whole.rrd");
    flightctl(&[
        "convert",
        dir.to_str().unwrap(),
        "--output",
        whole.to_str().unwrap(),
    ]);
    let truth_ticks = s["recording"]["segments"]
        .as_array()
        .unwrap()
        .iter()
        .map(|g| g["last_tick"].as_u64().unwrap() - g["first_tick"].as_u64().unwrap())
        .sum::<u64>();
    check(
        "check_rrd.py",
        &[
            whole.to_str().unwrap(),
            "--verify",
            "--expect-entity",
            // a row per truth sample
            &format!("/topics/truth/position:{truth_ticks}"),
        ],
    );
}

/// In lockstep a killed recorder is restarted into the next segment too, and a replay of each
/// stage over the two segments is bit-identical: past the gap it resumes from the stage's first
/// recorded output, as a restarted stage does.
#[test]
fn a_lockstep_run_with_a_restarted_recorder_replays_bit_for_bit_over_its_segments() {
    let _cpus = cpus_shared();
    let (name, out, mut child, pid) = start_run_with_recorder("segments", &["--duration", "120"]);
    // well into the hover (the pipeline flies tens of times faster than real time)
    wait_tick(&name, 20_000);
    unsafe { libc::kill(pid, libc::SIGKILL) };
    assert!(child.wait().unwrap().success());
    assert_no_shm(&name);
    let dir = run_dir(&out);
    let s = summary(&dir);
    assert_eq!(s["metrics"]["landed"], true, "{}", s["metrics"]);
    check_segments(&dir, &s);
    for stage in [
        Stage::Sensors,
        Stage::Attitude,
        Stage::Heightflow,
        Stage::Controller,
        Stage::Mixer,
    ] {
        let r = flightctl::replay::replay_stage(&dir, stage, &[]).unwrap();
        assert!(
            r.divergence.is_none(),
            "{stage:?}: {}",
            r.divergence.unwrap()
        );
        assert!(r.compared > 10_000, "{stage:?}: {}", r.compared);
    }
}

#[test]
fn streams_live_to_a_running_viewer_server() {
    let _cpus = cpus_shared();
    // a gRPC server of the real rerun CLI that saves what it receives
    let rerun = python().parent().unwrap().join("rerun");
    let saved = scratch("live").join("live.rrd");
    let port = 9800 + (std::process::id() % 150) as u16;
    let mut server = Command::new(&rerun)
        .args([
            "--port",
            &port.to_string(),
            "--bind",
            "127.0.0.1",
            "--save",
            saved.to_str().unwrap(),
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("rerun server");
    std::thread::sleep(Duration::from_secs(2));
    let out = scratch("live-runs");
    let name = pipeline("live");
    let url = format!("rerun+http://127.0.0.1:{port}/proxy");
    flightctl(&[
        "run",
        "--duration",
        "2",
        "--pipeline",
        &name,
        "--out",
        out.to_str().unwrap(),
        "--quiet",
        "--viewer",
        &url,
    ]);
    std::thread::sleep(Duration::from_secs(1));
    unsafe { libc::kill(server.id() as i32, libc::SIGINT) };
    let t0 = Instant::now();
    while server.try_wait().unwrap().is_none() && t0.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = server.kill();
    let _ = server.wait();
    check(
        "check_rrd.py",
        &[
            saved.to_str().unwrap(),
            "--allow-truncated",
            "--expect-entity",
            "/topics/attitude/euler:1000",
            "--expect-entity",
            "/world/vehicle:100",
        ],
    );
}

/// A recorder that is slow to start still records every tick from the first: the launcher
/// starts the plant only once every process it spawned has announced START (counted by pid).
/// A launcher that did not wait for the recorder fails this at once (the recorder here starts
/// 0.3 s late). The race it guards against — the monitor's own START (it runs in the launcher)
/// standing in for the recorder's, so that the plant flies while the recorder is still opening
/// its topics and the lockstep plant can wait 2 s for its first acknowledgement — depends on
/// the scheduler, so a launcher counting distinct stages instead of pids fails it only at
/// times.
/// Starts a recording run (`flightctl run` with `extra`) and returns (pipeline, out, flight,
/// recorder pid) once the plant is flying.
fn start_run_with_recorder(tag: &str, extra: &[&str]) -> (String, PathBuf, Flight, i32) {
    let out = scratch(tag);
    let name = pipeline(tag);
    let mut args = vec!["run"];
    args.extend_from_slice(extra);
    args.extend([
        "--pipeline",
        &name,
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ]);
    let child = spawn_flightctl(&args);
    let t0 = Instant::now();
    let (mut rec, mut plant) = (None, None);
    while (rec.is_none() || plant.is_none()) && t0.elapsed() < Duration::from_secs(30) {
        rec = rec.or_else(|| pid_of(&name, "recorder"));
        plant = plant.or_else(|| pid_of(&name, "plant"));
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(plant.is_some(), "the plant started");
    (name, out, child, rec.expect("recorder running"))
}

/// A lockstep recorder that stops coming round (SIGSTOP for 4 s: longer than the plant's 2 s
/// grace) but is alive is waited for, and records every sample (RELIABILITY finding 20).
#[test]
fn a_stalled_lockstep_recorder_is_waited_for_and_loses_nothing() {
    let _cpus = cpus_shared();
    let (name, out, mut child, pid) = start_run_with_recorder("stalledrec", &["--duration", "30"]);
    unsafe { libc::kill(pid, libc::SIGSTOP) };
    std::thread::sleep(Duration::from_secs(4));
    unsafe { libc::kill(pid, libc::SIGCONT) };
    assert!(child.wait().unwrap().success());
    assert_no_shm(&name);
    let run = run_dir(&out);
    let s = summary(&run);
    assert_eq!(s["completed"], true);
    let ticks = s["metrics"]["ticks"].as_u64().unwrap();
    let rec = &s["recorder"];
    // had the plant flown on without it, the stopped recorder's buffers would have been
    // overwritten: samples lost
    assert_eq!(rec["lost_total"], 0, "{rec}");
    for topic in [
        "quad/raw_imu",
        "quad/attitude",
        "quad/motor_pwm",
        "quad/truth",
    ] {
        let n = rec["counts"][topic].as_u64().unwrap();
        assert!(n >= ticks, "{n} samples of {topic} for {ticks} ticks");
    }
}

/// A lockstep recorder killed mid-flight does not hold the run up: its process is gone, so the
/// plant flies on without it after its 2 s grace.
#[test]
fn a_recorder_killed_at_the_start_of_a_lockstep_run_does_not_hold_it_up() {
    let _cpus = cpus_shared();
    let (name, out, mut child, pid) = start_run_with_recorder("killedrec", &["--duration", "30"]);
    unsafe { libc::kill(pid, libc::SIGKILL) };
    assert!(
        child.wait().unwrap().success(),
        "the flight goes on while its recorder restarts"
    );
    assert_no_shm(&name);
    let dir = run_dir(&out);
    let s = summary(&dir);
    assert_eq!(s["completed"], true);
    assert_eq!(s["metrics"]["landed"], true, "{}", s["metrics"]);
    assert_eq!(s["restarts"][0][0], "recorder", "{}", s["restarts"]);
    assert!(dir.join("run.1.mcap").exists());
}

#[test]
fn a_slow_starting_recorder_misses_no_tick() {
    let _cpus = cpus_shared();
    use std::os::unix::fs::PermissionsExt;
    let real = bin_dir();
    let dir = scratch("slow-recorder");
    // flightctl starts the binaries next to itself: a copy, with a recorder that starts 0.3 s late
    let bins = dir.join("bin");
    std::fs::create_dir_all(&bins).unwrap();
    for b in ["flightctl", "plant", "quad-stage"] {
        std::fs::copy(real.join(b), bins.join(b)).unwrap();
    }
    let wrapper = bins.join("recorder");
    std::fs::write(
        &wrapper,
        format!(
            "#!/bin/sh\nsleep 0.3\nexec '{}' \"$@\"\n",
            real.join("recorder").display()
        ),
    )
    .unwrap();
    std::fs::set_permissions(&wrapper, std::fs::Permissions::from_mode(0o755)).unwrap();
    for round in 0..6 {
        let name = pipeline(&format!("slowrec{round}"));
        let out = dir.join(format!("run{round}"));
        let status = Command::new(bins.join("flightctl"))
            .args([
                "run",
                "--pipeline",
                &name,
                "--duration",
                "3",
                "--quiet",
                "--out",
            ])
            .arg(&out)
            .env("RUST_LOG", "warn")
            .env("QUAD_CONFIG", repo_root().join("config"))
            .status()
            .unwrap();
        assert!(status.success(), "round {round}: flightctl run failed");
        assert_no_shm(&name);
        let run = run_dir(&out);
        let ticks = summary(&run)["metrics"]["ticks"].as_u64().unwrap();
        let rec: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run.join("recorder.json")).unwrap())
                .unwrap();
        assert!(ticks > 1000, "round {round}: {ticks} ticks");
        // every topic the chain publishes each tick, from tick 0 (the truth once more: END)
        for topic in every_tick_topics() {
            let n = rec["counts"][topic].as_u64().unwrap();
            assert!(
                n >= ticks,
                "round {round}: the recorder has {n} samples of {topic} for {ticks} ticks"
            );
        }
        // samples overwritten before the recorder's first read count as lost (finding 18)
        assert_eq!(rec["lost_total"], 0, "round {round}: {rec}");
    }
}

#[test]
fn a_real_time_recorder_under_sched_idle_loses_nothing_when_the_cpus_are_busy() {
    let _alone = CPUS.write().unwrap_or_else(|e| e.into_inner());
    // Two busy loops keep both CPUs runnable for the whole flight: a recorder left under
    // SCHED_IDLE would get almost no CPU and lose thousands of samples (29,310 in a 21 s run);
    // its watchdog must put it back under the normal policy in time.
    let busy = BusyLoops::start(2);
    let (dir, _) = fly_run("rt-idle-busy", &["--realtime", "--duration", "6"]);
    drop(busy);
    let rec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("recorder.json")).unwrap()).unwrap();
    assert_eq!(rec["lost_total"], 0, "{rec}");
    if rec["rt_idle"] == true {
        // with the CPUs busy the main thread cannot keep up under SCHED_IDLE
        assert_eq!(rec["rt_idle_returned"], true, "{rec}");
    }
}
