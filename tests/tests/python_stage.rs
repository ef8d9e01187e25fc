//! Stages written in Python (python/quadstack/stage.py) in the multi-process pipeline: the
//! attitude estimator's port (examples/python/attitude.py) flies a lockstep hover bit for bit
//! like the Rust stage, and the controller's (examples/python/controller.py) a lockstep mission;
//! both hot-swap in and out of a real-time flight on a default pipeline (doorbells on) without
//! losing a tick; a stage that raises is restarted, one of another layout version refused, and
//! without the venv `--stage-python` is refused in one line before anything starts.

use integration_tests::*;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// One test at a time: the real-time swap must not share the two CPUs with lockstep runs.
static ONE: Mutex<()> = Mutex::new(());

/// The test venv's python (iceoryx2's bindings), as `QUAD_PY` names it to flightctl.
fn venv_py() -> String {
    python().display().to_string()
}

fn example() -> String {
    repo_root()
        .join("examples/python/attitude.py")
        .display()
        .to_string()
}

fn controller() -> String {
    repo_root()
        .join("examples/python/controller.py")
        .display()
        .to_string()
}

fn truth(dir: &Path) -> Vec<u8> {
    std::fs::read(dir.join("truth.bin")).unwrap()
}

/// A stage file in the scratch folder `tag`: the example's estimator with `body` before main.
fn stage_file(tag: &str, body: &str) -> PathBuf {
    let dir = scratch(tag);
    std::fs::create_dir_all(&dir).unwrap();
    let f = dir.join("stage.py");
    std::fs::write(
        &f,
        format!(
            "import sys\nsys.path.insert(0, {:?})\nsys.path.insert(0, {:?})\nimport attitude\nfrom quadstack import stage, messages\n{body}\n",
            repo_root().join("examples/python").display().to_string(),
            repo_root().join("python").display().to_string(),
        ),
    )
    .unwrap();
    f
}

#[test]
fn a_lockstep_hover_with_the_python_attitude_stage_is_the_rust_stage_bit_for_bit() {
    let _one = ONE.lock().unwrap_or_else(|e| e.into_inner());
    let path = venv_py();
    let py = format!("attitude={}", example());
    let run = |tag: &str, extra: &[&str]| {
        let mut args = vec!["--duration", "5", "--no-record"];
        args.extend_from_slice(extra);
        fly_run_env(tag, &args, &[("QUAD_PY", &path)])
    };
    let (a, sa) = run("py-hover-a", &["--stage-python", &py]);
    let (b, _) = run("py-hover-b", &["--stage-python", &py]);
    let (r, _) = run("py-hover-rust", &[]);
    assert_eq!(sa["metrics"]["landed"], true, "{}", sa["metrics"]);
    assert!(truth(&a).len() > 1000);
    assert!(
        truth(&a) == truth(&b),
        "two runs with the Python stage differ"
    );
    assert!(
        truth(&a) == truth(&r),
        "the Python stage's flight is not the Rust stage's"
    );
    eprintln!(
        "python attitude stage: truth.bin ({} bytes) bit-identical to the Rust stage's run",
        truth(&a).len()
    );
}

/// Every tick from the first to the last once (in tick order: the recorder takes the two
/// writers' samples of a hand-over in either order, and logs a late one at the newest time it
/// has seen); the first and last tick.
fn every_tick_once(what: &str, mut ticks: Vec<u64>) -> (u64, u64) {
    ticks.sort_unstable();
    for w in ticks.windows(2) {
        assert_eq!(w[1], w[0] + 1, "{what} ticks {} then {}", w[0], w[1]);
    }
    (ticks[0], *ticks.last().unwrap())
}

#[test]
fn in_real_time_on_a_default_pipeline_attitude_and_controller_swap_to_python_and_back() {
    let _one = ONE.lock().unwrap_or_else(|e| e.into_inner());
    // a pipeline started the ordinary way (futex doorbells on); the supervisor starts the
    // shadows with the venv's python (QUAD_PY)
    std::env::set_var("QUAD_PY", venv_py());
    let (name, out, mut child) = start_run("py-swap", &["--realtime", "--duration", "24"]);
    wait_tick(&name, 2500);
    let stage_bin = bin_dir().join("quad-stage");
    let stage_bin = stage_bin.to_str().unwrap();
    let mut said = String::new();
    for (st, file) in [("attitude", example()), ("controller", controller())] {
        // (from a shell without the venv: the supervisor's Python runs the stage)
        said += &flightctl(&["swap", st, "--pipeline", &name, "--python", &file]);
        wait_tick(&name, tick(&name) + 1000);
        said += &flightctl(&["swap", st, "--pipeline", &name, "--bin", stage_bin]);
        wait_tick(&name, tick(&name) + 500);
    }
    eprintln!("{said}");
    assert!(child.wait().unwrap().success());
    assert_no_shm(&name);
    let dir = run_dir(&out);
    let s = summary(&dir);
    let swaps = s["swaps"].as_array().unwrap();
    assert_eq!(swaps.len(), 4, "{swaps:?}");
    for (w, (stage, python)) in swaps.iter().zip([
        ("attitude", true),
        ("attitude", false),
        ("controller", true),
        ("controller", false),
    ]) {
        assert_eq!(w["stage"], stage, "{w}");
        assert_eq!(
            w["binary"].as_str().unwrap().contains("python"),
            python,
            "{w}"
        );
        // the attitude stage steps on its input alone: its shadow is the old instance bit for
        // bit. The controller joins the height of its tick, which in real time is the one
        // that came within QUAD_DUE_WAIT_US of the wait's start: a Python instance starts that
        // wait tens of µs after a Rust one, so on a loaded machine the two may join different
        // heights on a tick (no tick is lost for it: every one is stepped once, checked below)
        if stage == "attitude" {
            assert_shadow_in_step(w);
        }
    }
    // every tick's attitude estimate and every tick's controller outputs once, across the
    // hand-overs
    let read = recording::read_run(&dir).unwrap();
    let att: Vec<ipc_types::AttitudeEst> = recording::topic(&read.messages).unwrap();
    let sp: Vec<ipc_types::Setpoint> = recording::topic(&read.messages).unwrap();
    let tm: Vec<ipc_types::ThrustMoments> = recording::topic(&read.messages).unwrap();
    let a = every_tick_once("attitude", att.iter().map(|a| a.header.tick).collect());
    let c = every_tick_once("setpoint", sp.iter().map(|x| x.header.tick).collect());
    every_tick_once("thrust_moments", tm.iter().map(|x| x.header.tick).collect());
    let h: Vec<u64> = swaps.iter().map(|w| w["tick"].as_u64().unwrap()).collect();
    assert!(a.0 < h[0] && h[1] < a.1, "{h:?}");
    assert!(c.0 < h[2] && h[3] < c.1, "{h:?}");
    // none lost in the recording (the recorder's count of sequence gaps)
    assert_eq!(s["recorder"]["lost_total"], 0, "{}", s["recorder"]);
    assert_eq!(s["recording_samples_lost"], 0, "{s}");
    assert!(
        s["restarts"].as_array().unwrap().is_empty(),
        "{}",
        s["restarts"]
    );
    assert_eq!(s["metrics"]["landed"], true, "{}", s["metrics"]);
    eprintln!(
        "hand-overs at ticks {h:?} ({:?}); {} attitude and {} controller ticks, none lost or twice",
        swaps
            .iter()
            .map(|w| w["shadow"].as_str().unwrap())
            .collect::<Vec<_>>(),
        a.1 - a.0 + 1,
        c.1 - c.0 + 1
    );
}

#[test]
fn a_lockstep_mission_with_the_python_controller_is_the_rust_controllers_bit_for_bit() {
    let _one = ONE.lock().unwrap_or_else(|e| e.into_inner());
    let py = venv_py();
    let stage = format!("controller={}", controller());
    let mission = repo_root().join("config/square.toml");
    let mission = mission.to_str().unwrap();
    let run = |tag: &str, extra: &[&str]| {
        let mut args = vec!["--mission", mission, "--no-record"];
        args.extend_from_slice(extra);
        fly_run_env(tag, &args, &[("QUAD_PY", &py)])
    };
    let (a, sa) = run("py-ctl-a", &["--stage-python", &stage]);
    let (b, _) = run("py-ctl-b", &["--stage-python", &stage]);
    let (r, sr) = run("py-ctl-rust", &[]);
    assert_eq!(sa["metrics"]["landed"], true, "{}", sa["metrics"]);
    assert_eq!(sa["monitor_samples_missed"], 0, "{sa}");
    assert!(truth(&a).len() > 1000);
    assert!(
        truth(&a) == truth(&b),
        "two runs with the Python controller differ"
    );
    assert!(
        truth(&a) == truth(&r),
        "the Python controller's flight is not the Rust controller's"
    );
    eprintln!(
        "python controller, square mission: truth.bin ({} bytes, {} ticks) bit-identical twice and to the Rust controller's run ({:.1}x vs {:.1}x real time)",
        truth(&a).len(),
        sa["metrics"]["ticks"],
        sa["speed"].as_f64().unwrap_or(0.0),
        sr["speed"].as_f64().unwrap_or(0.0)
    );
}

#[test]
fn a_python_stage_that_raises_is_restarted_and_one_of_another_layout_is_refused() {
    let _one = ONE.lock().unwrap_or_else(|e| e.into_inner());
    let path = venv_py();
    // raises once, at tick 1500 (its restarted instance, given --resume, does not)
    let f = stage_file(
        "py-raise",
        "def step(e, imu, joined):\n    if imu.header.tick == 1500 and '--resume' not in sys.argv:\n        raise RuntimeError('a bug at tick 1500')\n    return attitude.step(e, imu, joined)\n\nstage.main('attitude', attitude.fresh, attitude.resume, step)",
    );
    let py = format!("attitude={}", f.display());
    let (dir, s) = fly_run_env(
        "py-raise-run",
        &["--duration", "5", "--no-record", "--stage-python", &py],
        &[("QUAD_PY", &path)],
    );
    let restarts = s["restarts"].to_string();
    assert!(restarts.contains("attitude"), "{restarts}");
    assert_eq!(s["metrics"]["landed"], true, "{}", s["metrics"]);
    // resumed from its last output: the flight is the one without the fault
    let (r, _) = fly_run_env("py-raise-rust", &["--duration", "5", "--no-record"], &[]);
    assert!(
        truth(&dir) == truth(&r),
        "the restarted Python stage's flight differs"
    );
    eprintln!("raised at tick 1500, restarted: {restarts}");

    // built for another layout version: refused at start, both versions named
    let f = stage_file(
        "py-layout",
        "messages.LAYOUT_VERSION = 2\nstage.main('attitude', attitude.fresh, attitude.resume, attitude.step)",
    );
    let py = format!("attitude={}", f.display());
    let (name, _, args) = run_args("py-layout-run", &["--duration", "5", "--stage-python", &py]);
    let mut cmd = std::process::Command::new(bin_dir().join("flightctl"));
    cmd.args(&args)
        .env("QUAD_PY", &path)
        .env("QUAD_CONFIG", repo_root().join("config"));
    let o = output_within(&mut cmd, COMMAND_LIMIT, Some(&name));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    let ours = format!("layout version {}", ipc_types::LAYOUT_VERSION);
    assert!(
        err.contains("layout version 2") && err.contains(&ours),
        "{err}"
    );
    assert_no_shm(&name);
}

#[test]
fn without_the_venv_a_python_stage_is_refused_in_one_line_before_anything_starts() {
    let _one = ONE.lock().unwrap_or_else(|e| e.into_inner());
    let missing = scratch("py-novenv").join("no-venv/bin/python");
    let py = format!("attitude={}", example());
    let (name, out, args) = run_args("py-novenv-run", &["--duration", "5", "--stage-python", &py]);
    let mut cmd = std::process::Command::new(bin_dir().join("flightctl"));
    cmd.args(&args)
        .env("QUAD_PY", &missing)
        .env("QUAD_CONFIG", repo_root().join("config"));
    let o = output_within(&mut cmd, COMMAND_LIMIT, Some(&name));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "one line: {err}");
    assert!(
        lines[0].contains(&missing.display().to_string())
            && lines[0].contains("scripts/setup-python.sh"),
        "{err}"
    );
    // nothing started, nothing written
    assert_no_shm(&name);
    assert!(processes_of(&name).is_empty());
    let left: Vec<_> = std::fs::read_dir(&out)
        .map(|d| d.flatten().map(|e| e.file_name()).collect())
        .unwrap_or_default();
    assert!(left.is_empty(), "left in {}: {left:?}", out.display());
    eprintln!("refused: {}", lines[0]);
}
