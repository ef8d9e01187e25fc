//! Helpers of the end-to-end tests: where the binaries are, unique pipeline names, scratch
//! folders. Every test pipeline has its own name (its own iceoryx2 prefix) and sweeps its
//! shared memory afterwards.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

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

/// Runs `flightctl` with args; panics with its output on failure, or when it has not finished
/// within [`COMMAND_LIMIT`] (a pipeline that stalls must fail the test, never hang it).
pub fn flightctl(args: &[&str]) -> String {
    flightctl_env(args, &[])
}

/// [`flightctl`] with extra environment variables (inherited by the processes it starts).
pub fn flightctl_env(args: &[&str], env: &[(&str, &str)]) -> String {
    let mut cmd = Command::new(bin_dir().join("flightctl"));
    cmd.args(args)
        .env("RUST_LOG", "warn")
        .env("QUAD_CONFIG", repo_root().join("config"))
        .envs(env.iter().copied());
    let limit = limit_for(args);
    let out = output_within(&mut cmd, limit, pipeline_arg(args).as_deref());
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "flightctl {args:?} failed:\n{text}");
    text
}

/// The longest a control command (status, swap, restart, stop) may take.
pub const COMMAND_LIMIT: Duration = Duration::from_secs(120);

/// How long `flightctl bench` may run before it counts as hung.
pub const BENCH_LIMIT: Duration = Duration::from_secs(600);

/// How long a `flightctl` invocation may take: a run gets 2 × (its duration + 10 s) + 60 s (real
/// time runs at 1×, lockstep much faster; a loaded machine is slower), a bench [`BENCH_LIMIT`],
/// anything else
/// [`COMMAND_LIMIT`].
fn limit_for(args: &[&str]) -> Duration {
    if args.first() == Some(&"bench") {
        // a score of real-time flights of 10-20 s each, even with --quick
        return BENCH_LIMIT;
    }
    if !matches!(args.first(), Some(&"run") | Some(&"sim")) {
        return COMMAND_LIMIT;
    }
    let duration = args
        .iter()
        .position(|a| *a == "--duration")
        .and_then(|i| args.get(i + 1))
        .and_then(|d| d.parse::<f64>().ok())
        .unwrap_or(60.0);
    Duration::from_secs_f64(60.0 + 2.0 * (duration + 10.0))
}

fn pipeline_arg(args: &[&str]) -> Option<String> {
    args.iter()
        .position(|a| *a == "--pipeline")
        .and_then(|i| args.get(i + 1))
        .map(|s| s.to_string())
}

/// Runs `cmd` to completion and returns its output; when it is still running after `limit`,
/// stops it (and every process of `pipeline`, if given) and panics.
pub fn output_within(
    cmd: &mut Command,
    limit: Duration,
    pipeline: Option<&str>,
) -> std::process::Output {
    use std::io::Read;
    use std::process::Stdio;
    let mut child = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("command starts");
    let read = |mut r: Box<dyn Read + Send>| {
        std::thread::spawn(move || {
            let mut v = Vec::new();
            let _ = r.read_to_end(&mut v);
            v
        })
    };
    let out = read(Box::new(child.stdout.take().unwrap()));
    let err = read(Box::new(child.stderr.take().unwrap()));
    let t0 = Instant::now();
    let status = loop {
        if let Some(st) = child.try_wait().expect("wait") {
            break st;
        }
        if t0.elapsed() > limit {
            stop(&mut child, pipeline);
            panic!(
                "{cmd:?} still running after {:.0} s: stopped (pipeline {pipeline:?})",
                limit.as_secs_f64()
            );
        }
        std::thread::sleep(Duration::from_millis(1));
    };
    std::process::Output {
        status,
        stdout: out.join().unwrap(),
        stderr: err.join().unwrap(),
    }
}

/// Stops a launcher that overran: SIGTERM (it stops its stages and writes what it has), then
/// after 10 s SIGKILL to it and to every process left in its pipeline, and a sweep of the
/// pipeline's shared memory.
fn stop(child: &mut std::process::Child, pipeline: Option<&str>) {
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let t0 = Instant::now();
    while child.try_wait().ok().flatten().is_none() && t0.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = child.kill();
    let _ = child.wait();
    if let Some(p) = pipeline {
        for (pid, _) in processes_of(p) {
            unsafe { libc::kill(pid, libc::SIGKILL) };
        }
        std::thread::sleep(Duration::from_millis(100));
        for f in runtime::shm_files(p) {
            let _ = std::fs::remove_file(Path::new("/dev/shm").join(f));
        }
    }
}

/// A `flightctl run` started in the background. Waiting on it is bounded (see [`limit_for`]):
/// a pipeline that stalls fails its test instead of hanging the test binary; dropping it (a
/// failed assertion) stops the run and its stages.
pub struct Flight {
    child: std::process::Child,
    pipeline: Option<String>,
    limit: Duration,
    started: Instant,
}

impl Flight {
    pub fn id(&self) -> u32 {
        self.child.id()
    }
    /// Waits for the run to end; panics (after stopping it) once it overruns its limit.
    pub fn wait(&mut self) -> std::io::Result<std::process::ExitStatus> {
        loop {
            if let Some(st) = self.child.try_wait()? {
                return Ok(st);
            }
            if self.started.elapsed() > self.limit {
                stop(&mut self.child, self.pipeline.as_deref());
                panic!(
                    "run of pipeline {:?} still going after {:.0} s: stopped",
                    self.pipeline,
                    self.limit.as_secs_f64()
                );
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
    pub fn take_stderr(&mut self) -> Option<std::process::ChildStderr> {
        self.child.stderr.take()
    }
    pub fn try_wait(&mut self) -> std::io::Result<Option<std::process::ExitStatus>> {
        self.child.try_wait()
    }
}

impl Drop for Flight {
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            stop(&mut self.child, self.pipeline.as_deref());
        }
    }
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

/// Asserts that a swap of `summary.json`'s `swaps` had its shadow in step: every output it
/// compared equalled the old instance's (`"N/N same, …"`).
pub fn assert_shadow_in_step(swap: &serde_json::Value) {
    let shadow = swap["shadow"].as_str().unwrap();
    let (same, n) = shadow
        .split_once(" same")
        .unwrap()
        .0
        .split_once('/')
        .unwrap();
    assert_eq!(same, n, "{swap}");
}

pub fn summary(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

/// Asserts that a pipeline left no shared memory and no iceoryx2 management file behind.
pub fn assert_no_shm(pipeline: &str) {
    let left = runtime::shm_files(pipeline);
    assert!(
        left.is_empty(),
        "pipeline {pipeline} left /dev/shm files: {left:?}"
    );
    let left = runtime::root_files(pipeline);
    assert!(
        left.is_empty(),
        "pipeline {pipeline} left iceoryx2 files in {}: {left:?}",
        runtime::iox_root().display()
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

/// `flightctl run` in its own pipeline (named after `tag`) and scratch folder, with `extra`:
/// the pipeline's name, the scratch folder and the arguments.
pub fn run_args(tag: &str, extra: &[&str]) -> (String, PathBuf, Vec<String>) {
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
pub fn start_run(tag: &str, extra: &[&str]) -> (String, PathBuf, Flight) {
    let (name, out, args) = run_args(tag, extra);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let child = spawn_flightctl(&args);
    wait_supervisor(&out);
    (name, out, child)
}

/// Flies `flightctl run` with `extra` arguments in its own pipeline and scratch folder; returns
/// the run folder and its summary, after checking the pipeline left no shared memory.
pub fn fly_run(tag: &str, extra: &[&str]) -> (PathBuf, serde_json::Value) {
    fly_run_env(tag, extra, &[])
}

/// [`fly_run`] with extra environment variables.
pub fn fly_run_env(
    tag: &str,
    extra: &[&str],
    env: &[(&str, &str)],
) -> (PathBuf, serde_json::Value) {
    let (name, out, args) = run_args(tag, extra);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    flightctl_env(&args, env);
    assert_no_shm(&name);
    let dir = run_dir(&out);
    let s = summary(&dir);
    (dir, s)
}

/// Starts `flightctl run` with `args` in the background (the test drives it meanwhile).
/// `QUAD_TEST_LOG_DIR=<dir>`: each run's log (RUST_LOG=info) goes to `<dir>/<pipeline>.log`.
pub fn spawn_flightctl(args: &[&str]) -> Flight {
    spawn_flightctl_with(args, false)
}

/// [`spawn_flightctl`], with its stderr piped to the test when `pipe_stderr` (take it with
/// [`Flight::take_stderr`]).
pub fn spawn_flightctl_with(args: &[&str], pipe_stderr: bool) -> Flight {
    let pipeline = pipeline_arg(args);
    let mut cmd = Command::new(bin_dir().join("flightctl"));
    cmd.args(args)
        .env("RUST_LOG", "error")
        .env("QUAD_CONFIG", repo_root().join("config"));
    if let Some(dir) = std::env::var_os("QUAD_TEST_LOG_DIR") {
        let name = pipeline.clone().unwrap_or_else(|| "run".into());
        let path = Path::new(&dir).join(format!("{name}.log"));
        std::fs::create_dir_all(&dir).expect("QUAD_TEST_LOG_DIR can be created");
        let f = std::fs::File::create(&path)
            .unwrap_or_else(|e| panic!("cannot create {}: {e}", path.display()));
        cmd.env("RUST_LOG", "info").stderr(f);
    } else if pipe_stderr {
        cmd.stderr(std::process::Stdio::piped());
    }
    Flight {
        child: cmd.spawn().expect("flightctl starts"),
        pipeline,
        limit: limit_for(args),
        started: Instant::now(),
    }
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
    let mut cmd = Command::new(bin_dir().join("flightctl"));
    cmd.args(["status", "--json", "--pipeline", name]);
    let out = output_within(&mut cmd, COMMAND_LIMIT, None);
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
        if t0.elapsed() > Duration::from_secs(90) {
            // what each process last reported, for the diagnosis
            panic!("pipeline {name} stuck at tick {t}: {:?}", status(name));
        }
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
        // a fresh machine downloads the packages: bounded, generously
        let mut cmd = Command::new("bash");
        cmd.arg(repo_root().join("scripts/setup-python.sh"))
            .arg("--print-venv");
        let out = output_within(&mut cmd, Duration::from_secs(1200), None);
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
    let mut cmd = Command::new(python());
    cmd.arg(repo_root().join("tests/python").join(script))
        .args(args);
    let out = output_within(&mut cmd, Duration::from_secs(600), None);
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

/// The ground truth a run's monitor streamed to `dir/truth.bin`, sample by sample.
pub fn truth_of(dir: &Path) -> Vec<ipc_types::Truth> {
    let bytes = std::fs::read(dir.join("truth.bin")).expect("truth.bin");
    let n = std::mem::size_of::<ipc_types::Truth>();
    bytes
        .chunks_exact(n)
        .map(|c| {
            let mut t = ipc_types::Truth::default();
            // SAFETY: Truth is plain data of exactly `n` bytes; every bit pattern of its words
            // is a valid value
            unsafe {
                std::ptr::copy_nonoverlapping(
                    c.as_ptr(),
                    (&mut t as *mut ipc_types::Truth) as *mut u8,
                    n,
                )
            };
            t
        })
        .collect()
}

/// The closest the true path in `truth` came to `p` (x, y, height), m.
pub fn closest_pass(truth: &[ipc_types::Truth], p: [f64; 3]) -> f64 {
    truth
        .iter()
        .map(|t| {
            (0..3)
                .map(|i| (t.position[i] - p[i]).powi(2))
                .sum::<f64>()
                .sqrt()
        })
        .fold(f64::INFINITY, f64::min)
}

/// Busy loops beside a flight: the bench's.
pub use flightctl::bench::BusyLoops;

/// CPU time the hypervisor took from this machine's CPUs so far (the `steal` column of
/// /proc/stat, all CPUs), ms. No priority in the guest gets that time back: a real-time bound
/// allows a tick for each 2 ms of it.
pub fn host_steal_ms() -> u64 {
    let stat = std::fs::read_to_string("/proc/stat").unwrap_or_default();
    let ticks: u64 = stat
        .lines()
        .find(|l| l.starts_with("cpu "))
        .and_then(|l| l.split_whitespace().nth(8))
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as u64;
    ticks * 1000 / hz
}
