//! Stages written in Python (python/quadstack/stage.py) in the multi-process pipeline: the
//! attitude estimator's port (examples/python/attitude.py) flies a lockstep hover bit for bit
//! like the Rust stage, hot-swaps in and out of a real-time flight without losing a tick, is
//! restarted when it raises, and is refused when its messages are another layout version.

use integration_tests::*;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// One test at a time: the real-time swap must not share the two CPUs with lockstep runs.
static ONE: Mutex<()> = Mutex::new(());

/// PATH with the test venv's python3 (iceoryx2's bindings) first.
fn venv_path() -> String {
    let bin = python().parent().unwrap().to_path_buf();
    format!(
        "{}:{}",
        bin.display(),
        std::env::var("PATH").unwrap_or_default()
    )
}

fn example() -> String {
    repo_root()
        .join("examples/python/attitude.py")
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
    let path = venv_path();
    let py = format!("attitude={}", example());
    let run = |tag: &str, extra: &[&str]| {
        let mut args = vec!["--duration", "5", "--no-record"];
        args.extend_from_slice(extra);
        fly_run_env(tag, &args, &[("PATH", &path)])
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

#[test]
fn in_real_time_rust_python_rust_hot_swaps_lose_no_tick() {
    let _one = ONE.lock().unwrap_or_else(|e| e.into_inner());
    let path = venv_path();
    let (name, out, mut child) = {
        // (QUAD_BELLS=0: the Python stage wakes its readers through iceoryx2 events; the
        // supervisor starts the shadow with the python3 of its PATH)
        let saved = std::env::var("PATH").unwrap_or_default();
        std::env::set_var("QUAD_BELLS", "0");
        std::env::set_var("PATH", &path);
        let r = start_run("py-swap", &["--realtime", "--duration", "14"]);
        std::env::remove_var("QUAD_BELLS");
        std::env::set_var("PATH", saved);
        r
    };
    wait_tick(&name, 2500);
    let ex = example();
    let to_python = flightctl_env(
        &["swap", "attitude", "--pipeline", &name, "--python", &ex],
        &[("PATH", &path)],
    );
    wait_tick(&name, tick(&name) + 1000);
    let stage_bin = bin_dir().join("quad-stage");
    let to_rust = flightctl(&[
        "swap",
        "attitude",
        "--pipeline",
        &name,
        "--bin",
        stage_bin.to_str().unwrap(),
    ]);
    eprintln!("{to_python}{to_rust}");
    assert!(child.wait().unwrap().success());
    assert_no_shm(&name);
    let dir = run_dir(&out);
    let s = summary(&dir);
    let swaps = s["swaps"].as_array().unwrap();
    assert_eq!(swaps.len(), 2, "{swaps:?}");
    assert!(swaps[0]["binary"].as_str().unwrap().contains("python"));
    for w in swaps {
        assert_shadow_in_step(w);
    }
    // every tick's attitude estimate once, across both hand-overs
    let read = recording::read_run(&dir).unwrap();
    let att: Vec<ipc_types::AttitudeEst> = recording::topic(&read.messages).unwrap();
    // (in tick order: the recorder takes the two writers' samples of a hand-over in either
    // order, and logs a late one at the newest time it has seen)
    let mut ticks: Vec<u64> = att.iter().map(|a| a.header.tick).collect();
    ticks.sort_unstable();
    for w in ticks.windows(2) {
        assert_eq!(w[1], w[0] + 1, "attitude ticks {} then {}", w[0], w[1]);
    }
    let h = [
        swaps[0]["tick"].as_u64().unwrap(),
        swaps[1]["tick"].as_u64().unwrap(),
    ];
    assert!(ticks[0] < h[0] && h[1] < *ticks.last().unwrap(), "{h:?}");
    assert_eq!(s["metrics"]["landed"], true, "{}", s["metrics"]);
    eprintln!(
        "Rust -> Python at tick {} ({}), Python -> Rust at tick {} ({}); {} attitude ticks, none lost or twice",
        h[0], swaps[0]["shadow"], h[1], swaps[1]["shadow"], ticks.len()
    );
}

#[test]
fn a_python_stage_that_raises_is_restarted_and_one_of_another_layout_is_refused() {
    let _one = ONE.lock().unwrap_or_else(|e| e.into_inner());
    let path = venv_path();
    // raises once, at tick 1500 (its restarted instance, given --resume, does not)
    let f = stage_file(
        "py-raise",
        "def step(e, imu, joined):\n    if imu.header.tick == 1500 and '--resume' not in sys.argv:\n        raise RuntimeError('a bug at tick 1500')\n    return attitude.step(e, imu, joined)\n\nstage.main('attitude', attitude.fresh, attitude.resume, step)",
    );
    let py = format!("attitude={}", f.display());
    let (dir, s) = fly_run_env(
        "py-raise-run",
        &["--duration", "5", "--no-record", "--stage-python", &py],
        &[("PATH", &path)],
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
        .env("PATH", &path)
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
