//! Helpers of the end-to-end tests: where the binaries are, unique pipeline names, scratch
//! folders. Every test pipeline has its own name (its own iceoryx2 prefix) and sweeps its
//! shared memory afterwards.

use std::path::{Path, PathBuf};
use std::process::Command;

/// `target/release` (or debug): the folder of the binaries the tests drive.
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test exe");
    // target/<profile>/deps/<test> → target/<profile>
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("target dir")
        .to_path_buf();
    for b in ["flightctl", "plant", "quad-stage"] {
        assert!(
            dir.join(b).exists(),
            "{} missing: build the binaries first (`cargo build --release --bins`, done by scripts/test.sh)",
            dir.join(b).display()
        );
    }
    dir
}

pub fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// A pipeline name unique to this test and process.
pub fn pipeline(tag: &str) -> String {
    format!("t-{tag}-{}", std::process::id())
}

/// A fresh scratch folder under the target dir.
pub fn scratch(tag: &str) -> PathBuf {
    let d = bin_dir()
        .join("test-scratch")
        .join(format!("{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Runs `flightctl` with args; panics with its output on failure.
pub fn flightctl(args: &[&str]) -> String {
    let out = Command::new(bin_dir().join("flightctl"))
        .args(args)
        .env("RUST_LOG", "warn")
        .env("QUAD_CONFIG", repo_root().join("config"))
        .output()
        .expect("flightctl runs");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "flightctl {args:?} failed:\n{text}");
    text
}

/// The single run folder in `out`.
pub fn run_dir(out: &Path) -> PathBuf {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(out)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.join("summary.json").exists())
        .collect();
    assert_eq!(dirs.len(), 1, "one run folder in {}", out.display());
    dirs.pop().unwrap()
}

pub fn summary(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

/// Asserts that a pipeline left no shared memory behind.
pub fn assert_no_shm(pipeline: &str) {
    let left = runtime::shm_files(pipeline);
    assert!(
        left.is_empty(),
        "pipeline {pipeline} left /dev/shm files: {left:?}"
    );
}

/// Pids of the processes started for a pipeline (they carry it in their environment), with the
/// file name of their executable.
pub fn processes_of(pipeline: &str) -> Vec<(i32, String)> {
    let needle = format!("QUAD_PIPELINE={pipeline}");
    let mut found = vec![];
    for e in std::fs::read_dir("/proc").into_iter().flatten().flatten() {
        let Ok(env) = std::fs::read(e.path().join("environ")) else {
            continue;
        };
        if !env.split(|b| *b == 0).any(|kv| kv == needle.as_bytes()) {
            continue;
        }
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let cmd = std::fs::read(e.path().join("cmdline")).unwrap_or_default();
        let argv0 =
            String::from_utf8_lossy(cmd.split(|b| *b == 0).next().unwrap_or(&[])).into_owned();
        let exe = Path::new(&argv0)
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        found.push((pid, exe));
    }
    found
}

/// `flightctl run` in its own pipeline (named after `tag`) and scratch folder, with `extra`.
fn run_args(tag: &str, extra: &[&str]) -> (String, PathBuf, Vec<String>) {
    let out = scratch(tag);
    let name = pipeline(tag);
    let mut args: Vec<String> = [
        "run",
        "--pipeline",
        &name,
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ]
    .iter()
    .map(|a| a.to_string())
    .collect();
    args.extend(extra.iter().map(|a| a.to_string()));
    (name, out, args)
}

/// Starts `flightctl run` with `extra` in its own pipeline and scratch folder, in the background,
/// and waits until its supervisor answers; returns the pipeline name, the scratch folder and the
/// child (the test drives the pipeline meanwhile).
pub fn start_run(tag: &str, extra: &[&str]) -> (String, PathBuf, std::process::Child) {
    let (name, out, args) = run_args(tag, extra);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let child = spawn_flightctl(&args);
    wait_supervisor(&out);
    (name, out, child)
}

/// Flies `flightctl run` with `extra` arguments in its own pipeline and scratch folder; returns
/// the run folder and its summary, after checking the pipeline left no shared memory.
pub fn fly_run(tag: &str, extra: &[&str]) -> (PathBuf, serde_json::Value) {
    let (name, out, args) = run_args(tag, extra);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    flightctl(&args);
    assert_no_shm(&name);
    let dir = run_dir(&out);
    let s = summary(&dir);
    (dir, s)
}

/// Starts `flightctl run` with `args` in the background (the test drives it meanwhile).
pub fn spawn_flightctl(args: &[&str]) -> std::process::Child {
    Command::new(bin_dir().join("flightctl"))
        .args(args)
        .env("RUST_LOG", "error")
        .env("QUAD_CONFIG", repo_root().join("config"))
        .spawn()
        .expect("flightctl starts")
}

// ---------------------------------------------------------------------------------------------
// Driving a running pipeline (supervisor, chaos, soak, poison tests)
// ---------------------------------------------------------------------------------------------

/// Waits until the supervisor of a run in `out` answers control requests (it announces itself
/// with `supervisor.json` in the run folder).
pub fn wait_supervisor(out: &Path) {
    let t0 = std::time::Instant::now();
    loop {
        let found = std::fs::read_dir(out)
            .map(|rd| {
                rd.flatten()
                    .any(|e| e.path().join("supervisor.json").exists())
            })
            .unwrap_or(false);
        if found {
            return;
        }
        assert!(
            t0.elapsed() < std::time::Duration::from_secs(60),
            "no supervisor came up in {}",
            out.display()
        );
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
}

/// `flightctl status --json` of a running pipeline (None while it does not answer).
pub fn status(name: &str) -> Option<serde_json::Value> {
    let out = Command::new(bin_dir().join("flightctl"))
        .args(["status", "--json", "--pipeline", name])
        .output()
        .ok()?;
    if !out.status.success() {
        return None;
    }
    serde_json::from_slice(&out.stdout).ok()
}

/// The plant's tick as the supervisor last saw it (0 when it does not answer).
pub fn tick(name: &str) -> u64 {
    status(name).and_then(|s| s["tick"].as_u64()).unwrap_or(0)
}

/// Waits until the plant reached `at_least` (panics after 90 s of wall time). Polls less often
/// while far away (each poll starts a `flightctl status` process, which loads the machine a
/// real-time pipeline runs on): at most a third of the remaining real-time span, at least 20 ms.
pub fn wait_tick(name: &str, at_least: u64) {
    let t0 = std::time::Instant::now();
    loop {
        let t = tick(name);
        if t >= at_least {
            return;
        }
        assert!(
            t0.elapsed() < std::time::Duration::from_secs(90),
            "pipeline {name} stuck at tick {t}"
        );
        let remaining_ms = (at_least - t) * 2; // 500 Hz in real time; lockstep is faster
        std::thread::sleep(std::time::Duration::from_millis(
            (remaining_ms / 3).clamp(20, 500),
        ));
    }
}

/// The row of `stage` in a status answer.
pub fn stage_row(st: &serde_json::Value, stage: &str) -> Option<serde_json::Value> {
    st["processes"]
        .as_array()?
        .iter()
        .find(|p| p["stage"] == stage)
        .cloned()
}

/// Resident set size of a process in kB (None once it is gone).
pub fn rss_kb(pid: i32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
}

/// Number and total size (bytes) of a pipeline's files in /dev/shm.
pub fn shm_usage(pipeline: &str) -> (usize, u64) {
    let files = runtime::shm_files(pipeline);
    let bytes = files
        .iter()
        .filter_map(|f| std::fs::metadata(Path::new("/dev/shm").join(f)).ok())
        .map(|m| m.len())
        .sum();
    (files.len(), bytes)
}

/// Lifecycle events of a recorded run (the `quad/lifecycle` topic of its MCAP).
pub fn recorded_lifecycle(mcap: &Path) -> Vec<ipc_types::StageStatus> {
    let read = recording::read_messages(mcap).expect("readable MCAP");
    read.messages
        .iter()
        .filter(|m| m.topic == ipc_types::STAGE_STATUS.name)
        .map(|m| recording::decode(&m.data).expect("lifecycle decodes"))
        .collect()
}

// ---------------------------------------------------------------------------------------------
// The Python checkers (tests/python) with the real clients (rerun-sdk, mcap)
// ---------------------------------------------------------------------------------------------

/// The test's Python virtual environment (installed by the test command's own script).
pub fn python() -> PathBuf {
    static PY: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    PY.get_or_init(|| {
        let out = Command::new("bash")
            .arg(repo_root().join("scripts/setup-python.sh"))
            .arg("--print-venv")
            .output()
            .expect("setup-python runs");
        assert!(
            out.status.success(),
            "setup-python failed:\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let venv = String::from_utf8_lossy(&out.stdout)
            .lines()
            .last()
            .expect("venv path")
            .trim()
            .to_string();
        PathBuf::from(venv).join("bin/python")
    })
    .clone()
}

/// Runs a checker of tests/python; panics with its output when it fails; returns its JSON.
pub fn check(script: &str, args: &[&str]) -> serde_json::Value {
    let out = Command::new(python())
        .arg(repo_root().join("tests/python").join(script))
        .args(args)
        .output()
        .expect("checker runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{script} {args:?} failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_str(&stdout).unwrap_or(serde_json::Value::Null)
}

/// What a recorder killed -9 left: the MCAP is readable up to `until_s` of sim time less one
/// second (the last chunk in flight may be lost), the official reader accepts it as truncated,
/// and `rerun rrd verify` passes on the .rrd written so far. Returns the last truth time read.
pub fn check_killed_recording(dir: &Path, until_s: f64) -> f64 {
    let read = recording::read_messages(&dir.join("run.mcap")).expect("readable MCAP");
    let last = read
        .messages
        .iter()
        .filter(|m| m.topic == ipc_types::TRUTH.name)
        .map(|m| m.log_time)
        .max()
        .expect("truth recorded") as f64
        * 1e-9;
    assert!(
        last >= until_s - 1.0,
        "MCAP readable up to {last:.2} s of the {until_s:.2} s recorded"
    );
    let j = check(
        "check_mcap.py",
        &[dir.join("run.mcap").to_str().unwrap(), "--allow-truncated"],
    );
    assert!(
        j["quad/truth"]["count"].as_u64().unwrap_or(0) as f64 >= (until_s - 1.0) * 400.0,
        "{}",
        j["quad/truth"]
    );
    check(
        "check_rrd.py",
        &[
            dir.join("run.rrd").to_str().unwrap(),
            "--allow-truncated",
            "--verify",
            "--expect-entity",
            &format!(
                "/topics/truth/position:{}",
                ((until_s - 1.0) * 200.0) as u64
            ),
        ],
    );
    last
}
