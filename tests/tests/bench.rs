//! Smoke test of the bench command: it runs and reports every row (no timing is asserted).

use integration_tests::*;

/// One bench at a time: two would share the two CPUs and each measure the other.
static ONE: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn bench_runs_and_reports_every_row() {
    let _one = ONE.lock().unwrap_or_else(|e| e.into_inner());
    // the venv's python (iceoryx2's bindings): the Python stage's rows are measured
    let py = python().display().to_string();
    let text = flightctl_env(&["bench", "--quick"], &[("QUAD_PY", &py)]);
    for row in [
        "plant step",
        "stack step",
        "in-process harness",
        "lockstep plant + test stage",
        "lockstep full stack, recorder off",
        "lockstep full stack, recorder on",
        "pinned to one CPU",
        "MCAP size",
        ".rrd size",
        "recorder CPU",
        "raw iceoryx2 ping-pong, event + WaitSet",
        "raw iceoryx2 ping-pong, busy-poll",
        "per hop through the stage runtime",
        "per hop through the stage runtime, spin before block",
        "raw ping-pong, iceoryx2 samples + futex doorbell, one CPU",
        "per hop through the stage runtime, doorbells on one CPU",
        "lockstep full stack, recorder on, before: no doorbells",
        "lockstep full stack, recorder on, before: the hand-over always by sleeping",
        "observers on CPU 1, before: no doorbells",
        "recorder off, before: no spin",
        "recorder on, before: no spin",
        "lockstep full stack, recorder on, before: not split over the CPUs",
        "real-time sensor→actuator, recorder off, before: no doorbells",
        "real-time sensor→actuator, recorder off, before: the normal scheduler",
        "real-time sensor→actuator, recorder on, two busy loops |",
        "real-time sensor→actuator, recorder on, two busy loops, before: the normal scheduler",
        "real-time sensor→actuator, recorder on, two busy loops, tuned |",
        "recorder off, stages on CPU 0, observers on CPU 1",
        "recorder on, stages on CPU 0, observers on CPU 1",
        "real-time sensor→actuator, recorder off, tuned |",
        "real-time sensor→actuator, recorder on, tuned |",
        "real-time sensor→actuator, recorder off, tuned, before: the chain not pinned",
        "real-time sensor→actuator, recorder on, tuned, before: the chain not pinned",
        "real-time sensor→actuator, recorder off",
        "real-time sensor→actuator, recorder on",
        "recorder throughput",
        "recorder CPU, real time",
        "peak RSS plant",
        "peak RSS sensors",
        "peak RSS attitude",
        "peak RSS heightflow",
        "peak RSS controller",
        "peak RSS mixer",
        "peak RSS recorder",
        "shared memory in use",
        "stage restart (attitude)",
        "stage swap (controller)",
    ] {
        assert!(text.contains(row), "row `{row}` missing:\n{text}");
    }
    assert_python_rows(&text);
}

/// The Python stage's rows, beside the Rust stage's, in both wake-up modes.
fn assert_python_rows(text: &str) {
    for mode in ["doorbells", "events (QUAD_BELLS=0)"] {
        for who in ["Rust", "Python"] {
            for row in [
                format!("per hop through the attitude stage, {who}, {mode}"),
                format!("lockstep full stack, {who} attitude stage, {mode}"),
                format!("real-time sensor→actuator, {who} attitude stage, {mode}"),
            ] {
                assert!(text.contains(&row), "row `{row}` missing:\n{text}");
            }
        }
    }
    assert!(!text.contains("not measured"), "{text}");
}

#[test]
fn bench_only_python_measures_the_python_stage_on_doorbells_and_events() {
    let _one = ONE.lock().unwrap_or_else(|e| e.into_inner());
    let py = python().display().to_string();
    let text = flightctl_env(
        &["bench", "--quick", "--only", "python"],
        &[("QUAD_PY", &py)],
    );
    assert_python_rows(&text);
}

/// A/B in one run: this build on both sides here (another tree's `target/release` in use);
/// each side's rows carry the revision its runs recorded.
#[test]
fn bench_against_another_build_flies_both_side_by_side() {
    let _one = ONE.lock().unwrap_or_else(|e| e.into_inner());
    let dir = bin_dir().display().to_string();
    let text = flightctl(&["bench", "--quick", "--against", &dir]);
    for row in [
        "| plant step",
        "| stack step",
        "| in-process harness |",
        "| A/B in-process harness (`flightctl sim`), this build (git ",
        &format!("| A/B in-process harness (`flightctl sim`), the build in {dir} (git "),
        "| A/B lockstep full stack, recorder on (`flightctl run`), this build (git ",
        &format!(
            "| A/B lockstep full stack, recorder on (`flightctl run`), the build in {dir} (git "
        ),
    ] {
        assert!(text.contains(row), "row `{row}` missing:\n{text}");
    }
    // a folder without a build: one clear line, nothing measured
    let missing = scratch("bench-against");
    let out = std::process::Command::new(bin_dir().join("flightctl"))
        .args(["bench", "--quick", "--against", missing.to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains(&format!("no flightctl in {}", missing.display()))
            && !err.contains("panicked"),
        "{err}"
    );
    assert!(
        out.stdout.is_empty(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
}

#[test]
fn replay_republishes_a_recording() {
    let out = scratch("republish");
    let name = pipeline("republish");
    flightctl(&[
        "run",
        "--duration",
        "1",
        "--pipeline",
        &name,
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ]);
    let dir = run_dir(&out);
    let text = flightctl(&[
        "replay",
        dir.join("run.mcap").to_str().unwrap(),
        "--pipeline",
        &name,
    ]);
    assert!(text.contains("replayed "), "{text}");
    let n: u64 = text.split_whitespace().nth(1).unwrap().parse().unwrap();
    assert!(n > 1000, "{text}");
    runtime::sweep_shm(&name);
}
