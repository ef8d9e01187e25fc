//! The tuned real-time profile (`flightctl run --realtime --tuned`): its stages poll for their
//! inputs under SCHED_FIFO (when the user may set it), each pinned to its chain CPU. A test file
//! of its own, so that its polling processes run beside no other test's pipeline (cargo runs the
//! test files one after another).

use integration_tests::*;

/// Hot swap under the tuned profile. The shadow's run loop once found the lifecycle topic's
/// heartbeats waiting on every turn without ever taking them: a busy loop that, at the old
/// instance's SCHED_FIFO priority on the same pinned CPU, starved the old instance, the plant and
/// the controller until the swap timed out after 20 s (the first attitude swap failed, the
/// mixer's failsafe took over). Every stage must hand over, and the flight go on.
#[test]
fn every_stage_swaps_under_the_tuned_real_time_profile() {
    let (name, out, mut child) = start_run(
        "swap-tuned",
        &["--realtime", "--tuned", "--duration", "10", "--no-record"],
    );
    wait_tick(&name, 1500); // airborne
    for stage in ["sensors", "attitude", "heightflow", "controller", "mixer"] {
        let said = flightctl(&["swap", stage, "--pipeline", &name]);
        assert!(said.contains("swapped at tick"), "{stage}: {said}");
    }
    assert!(child.wait().unwrap().success());
    let s = summary(&run_dir(&out));
    assert_eq!(s["completed"], true, "{s}");
    assert_eq!(s["metrics"]["landed"], true, "{s}");
    assert_eq!(s["metrics"]["crash"], false, "{s}");
    let swaps = s["swaps"].as_array().unwrap();
    assert_eq!(swaps.len(), 5, "{swaps:?}");
    for w in swaps {
        assert_ne!(w["old_pid"], w["new_pid"], "{w}");
        // the shadow computed what the old instance did, tick by tick: heightflow's once reused
        // a range or flow sample the old instance had used (RELIABILITY finding 23, 0/50), and
        // the controller's found heightflow's height of a due tick or not, as the race between
        // the two went (finding 24: 1-13/50 until it waited for a due height)
        assert_shadow_in_step(w);
    }
    assert!(s["restarts"].as_array().unwrap().is_empty(), "{s}");
    assert_no_shm(&name);
}
