//! Flying the vehicle from outside: a mission file flown in lockstep (twice: the same run; its
//! recording replays the controller bit for bit), and `flightctl cmd` in real time (take off, a
//! square of waypoints, land), with the commander's refusals of bad commands.

use integration_tests::*;
use ipc_types::*;
use std::time::{Duration, Instant};

/// The corners of config/square.toml.
const SQUARE: [[f64; 3]; 4] = [
    [0.5, 0.5, 0.8],
    [-0.5, 0.5, 0.8],
    [-0.5, -0.5, 0.8],
    [0.5, -0.5, 0.8],
];

fn square_file() -> String {
    repo_root().join("config/square.toml").display().to_string()
}

/// Every corner of the square passed within 0.15 m by the true path; returns the largest miss.
fn passes_every_corner(dir: &std::path::Path) -> f64 {
    let truth = truth_of(dir);
    let misses: Vec<f64> = SQUARE.iter().map(|c| closest_pass(&truth, *c)).collect();
    for (c, m) in SQUARE.iter().zip(&misses) {
        assert!(
            *m <= 0.15,
            "corner {c:?} missed by {m:.3} m (all: {misses:?})"
        );
    }
    misses.iter().cloned().fold(0.0, f64::max)
}

/// One flight at a time: the lockstep runs beside the real-time one on two cores would make it
/// miss deadlines, and track the square worse than its bound for a reason that is not its own.
static ONE: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn a_mission_flown_twice_in_lockstep_is_the_same_run_and_its_controller_replays_bit_for_bit() {
    let _one = ONE.lock().unwrap_or_else(|e| e.into_inner());
    let args = ["--mission", &square_file(), "--seed", "3"];
    let (a, sa) = fly_run("mission-a", &args);
    let (b, _) = fly_run("mission-b", &args);
    let m = &sa["metrics"];
    assert_eq!(m["collision"], false, "{m}");
    assert_eq!(m["landed"], true, "{m}");
    let ta = std::fs::read(a.join("truth.bin")).unwrap();
    assert!(
        ta == std::fs::read(b.join("truth.bin")).unwrap(),
        "two runs of one mission differ"
    );
    let miss = passes_every_corner(&a);
    eprintln!("lockstep square: largest corner miss {miss:.3} m");
    for stage in [Stage::Controller, Stage::Mixer] {
        let r = flightctl::replay::replay_stage(&a.join("run.mcap"), stage, &[]).unwrap();
        assert!(
            r.divergence.is_none(),
            "{stage:?}: {}",
            r.divergence.unwrap()
        );
    }
    // the recording holds the mission in the setpoint, waypoint by waypoint
    let read = recording::read_run(&a).unwrap();
    let sp: Vec<Setpoint> = recording::topic(&read.messages).unwrap();
    let last = sp.iter().map(|s| s.mission_index).max().unwrap();
    assert_eq!(last, 4, "every waypoint flown");
    // the room in the viewer: the drawn vehicle and its estimate, both trails, the setpoint,
    // the waypoints and their route
    check(
        "check_rrd.py",
        &[
            a.join("run.rrd").to_str().unwrap(),
            "--streamed",
            "--expect-entity",
            "/world/vehicle/body",
            "--expect-entity",
            "/world/estimate/body",
            "--expect-entity",
            "/world/trajectory:10",
            "--expect-entity",
            "/world/estimated_trajectory:10",
            "--expect-entity",
            "/world/setpoint:100",
            "--expect-entity",
            "/world/waypoints",
            "--expect-entity",
            "/world/waypoints/route",
        ],
    );
}

/// `flightctl cmd` with `args`: its exit status and its line.
fn cmd(name: &str, args: &[&str]) -> (bool, String) {
    let mut c = std::process::Command::new(bin_dir().join("flightctl"));
    c.arg("cmd").args(args).args(["--pipeline", name]);
    let out = output_within(&mut c, Duration::from_secs(20), None);
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    (out.status.success(), text)
}

/// Waits until the commander's setpoint satisfies `done` (up to `limit`).
fn wait_setpoint(name: &str, limit: Duration, done: impl Fn(&Setpoint) -> bool) -> Setpoint {
    let sp = runtime::peek::Peek::<Setpoint>::open(name)
        .unwrap()
        .expect("the setpoint topic");
    let t0 = Instant::now();
    let mut last = None;
    loop {
        while let Some(s) = sp.take().unwrap() {
            last = Some(s);
        }
        if let Some(s) = last.filter(|s| done(s)) {
            return s;
        }
        assert!(t0.elapsed() < limit, "setpoint never got there: {last:?}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn in_real_time_flightctl_cmd_takes_off_flies_a_square_and_lands() {
    let _one = ONE.lock().unwrap_or_else(|e| e.into_inner());
    let (name, out, mut child) = start_run(
        "cmd-square",
        &["--realtime", "--commanded", "--duration", "90"],
    );
    // on the ground until told: refused before the calibration, accepted after it
    let t0 = Instant::now();
    loop {
        let (ok, text) = cmd(&name, &["takeoff", "0.8"]);
        if ok {
            assert!(
                text.contains("takeoff (id") && text.contains("accepted"),
                "{text}"
            );
            break;
        }
        assert!(text.contains("the calibration is not done"), "{text}");
        assert!(t0.elapsed() < Duration::from_secs(20), "{text}");
        std::thread::sleep(Duration::from_millis(200));
    }
    wait_setpoint(&name, Duration::from_secs(20), |s| s.phase == phase::HOVER);
    // bad commands: refused with their reasons, and the flight goes on
    let (ok, text) = cmd(&name, &["goto", "3", "0", "0.8"]);
    assert!(!ok && text.contains("outside the flight area"), "{text}");
    let (ok, text) = cmd(&name, &["vel", "0.1", "0", "0", "--for", "1000"]);
    assert!(!ok && text.contains("a value out of range"), "{text}");
    let (ok, text) = cmd(&name, &["takeoff", "0.5"]);
    assert!(!ok && text.contains("refused: flying"), "{text}");
    let bad = ControlRequest::with_text(control::COMMAND, 0, "{\"kind\": \"flip\"}").unwrap();
    let r = runtime::control::request(&name, bad, Duration::from_secs(3)).unwrap();
    assert!(
        r.ok == 0 && r.text().contains("unknown command `flip`"),
        "{}",
        r.text()
    );
    // the square, then land
    let (ok, text) = cmd(&name, &["mission", &square_file()]);
    assert!(ok, "{text}");
    wait_setpoint(&name, Duration::from_secs(60), |s| s.mission_index == 4);
    let (ok, text) = cmd(&name, &["land"]);
    assert!(ok, "{text}");
    assert!(
        child.wait().unwrap().success(),
        "the run ends after the landing"
    );
    assert_no_shm(&name);
    let dir = run_dir(&out);
    let s = summary(&dir);
    assert_eq!(s["metrics"]["collision"], false, "{}", s["metrics"]);
    assert_eq!(s["metrics"]["landed"], true, "{}", s["metrics"]);
    let miss = passes_every_corner(&dir);
    eprintln!("real-time square: largest corner miss {miss:.3} m");
    // every command and its answer are in the recording
    let read = recording::read_run(&dir).unwrap();
    let sent: Vec<Command> = recording::topic(&read.messages).unwrap();
    let acks: Vec<CommandAck> = recording::topic(&read.messages).unwrap();
    assert!(sent.len() >= 6, "{}", sent.len());
    for c in &sent {
        assert!(
            acks.iter().any(|a| a.id == c.id),
            "no ack of command {}",
            c.id
        );
    }
    // and in the viewer's commands log: each command and each answer a line
    check(
        "check_rrd.py",
        &[
            dir.join("run.rrd").to_str().unwrap(),
            "--streamed",
            "--expect-entity",
            &format!("/commands:{}", 2 * sent.len()),
        ],
    );
}
