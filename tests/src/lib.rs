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

/// Flies `flightctl run` with `extra` arguments in its own pipeline and scratch folder; returns
/// the run folder and its summary, after checking the pipeline left no shared memory.
pub fn fly_run(tag: &str, extra: &[&str]) -> (PathBuf, serde_json::Value) {
    let out = scratch(tag);
    let name = pipeline(tag);
    let mut args = vec![
        "run",
        "--pipeline",
        &name,
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ];
    args.extend_from_slice(extra);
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
