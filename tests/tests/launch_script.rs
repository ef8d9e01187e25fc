//! `scripts/launch.sh`: flies, writes the run folder, leaves no process or shared memory behind,
//! also when interrupted with Ctrl-C (SIGINT to the process group).

use integration_tests::*;
use std::os::unix::process::CommandExt;
use std::process::Command;
use std::time::{Duration, Instant};

fn pids_of_pipeline(name: &str) -> Vec<i32> {
    processes_of(name).into_iter().map(|(pid, _)| pid).collect()
}

#[test]
fn launch_script_flies_and_cleans_up() {
    let out = scratch("launch");
    let name = pipeline("launch");
    let st = Command::new("bash")
        .arg(repo_root().join("scripts/launch.sh"))
        .args([
            "--duration",
            "3",
            "--seed",
            "5",
            "--pipeline",
            &name,
            "--out",
            out.to_str().unwrap(),
            "--quiet",
        ])
        .env("QUAD_SKIP_BUILD", "1")
        .status()
        .unwrap();
    assert!(st.success());
    let s = summary(&run_dir(&out));
    assert_eq!(s["metrics"]["landed"], true);
    assert_eq!(s["seed"], 5);
    assert_no_shm(&name);
    assert!(pids_of_pipeline(&name).is_empty());
}

#[test]
fn ctrl_c_leaves_nothing_behind() {
    let out = scratch("ctrlc");
    let name = pipeline("ctrlc");
    let mut child = Command::new("bash")
        .arg(repo_root().join("scripts/launch.sh"))
        .args([
            "--duration",
            "600",
            "--pipeline",
            &name,
            "--out",
            out.to_str().unwrap(),
            "--quiet",
        ])
        .env("QUAD_SKIP_BUILD", "1")
        .process_group(0)
        .spawn()
        .unwrap();
    // let it fly a little
    let t0 = Instant::now();
    while pids_of_pipeline(&name).len() < 6 && t0.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(500));
    // Ctrl-C in a terminal: SIGINT to the whole foreground process group
    unsafe { libc::kill(-(child.id() as i32), libc::SIGINT) };
    let st = child.wait().unwrap();
    assert!(!st.success(), "an interrupted run reports failure");
    let t0 = Instant::now();
    while !pids_of_pipeline(&name).is_empty() && t0.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(
        pids_of_pipeline(&name).is_empty(),
        "processes left: {:?}",
        pids_of_pipeline(&name)
    );
    assert_no_shm(&name);
}
