//! End to end: the whole stack as separate processes, lockstep, noise on, 60 s hover for a fixed
//! list of seeds; and the in-process harness is bit-identical to the multi-process run, however
//! the lockstep processes wake each other.

use integration_tests::*;

fn hover(seed: u64, duration: &str) -> (std::path::PathBuf, serde_json::Value) {
    fly_run(
        &format!("hover{seed}"),
        &["--duration", duration, "--seed", &seed.to_string()],
    )
}

fn check_hover(seed: u64) {
    let (_, s) = hover(seed, "60");
    let m = &s["metrics"];
    let f = |k: &str| m[k].as_f64().unwrap();
    assert_eq!(m["collision"], false, "seed {seed}: {m}");
    assert_eq!(m["crash"], false, "seed {seed}: {m}");
    assert_eq!(m["landed"], true, "seed {seed}: {m}");
    assert!(
        f("hover_s") >= 59.99,
        "seed {seed}: hovered {}",
        f("hover_s")
    );
    assert!(
        f("max_horizontal_m") < 0.5,
        "seed {seed}: drifted {} m",
        f("max_horizontal_m")
    );
    assert!(
        f("rms_height_m") <= 0.02,
        "seed {seed}: height RMS {}",
        f("rms_height_m")
    );
    assert!(
        f("rms_roll_deg") <= 1.0 && f("rms_pitch_deg") <= 1.0,
        "seed {seed}: {m}"
    );
    assert_eq!(s["recording_samples_lost"], 0, "seed {seed}");
    assert_eq!(s["monitor_samples_missed"], 0, "seed {seed}");
}

#[test]
fn hover_60s_seed_1() {
    check_hover(1);
}

#[test]
fn hover_60s_seed_2() {
    check_hover(2);
}

#[test]
fn hover_60s_seed_3() {
    check_hover(3);
}

#[test]
fn harness_is_bit_identical_to_multi_process() {
    let (dir, s) = hover(7, "5");
    assert_eq!(s["completed"], true);
    let mp = std::fs::read(dir.join("truth.bin")).unwrap();
    let h = dir.join("harness-truth.bin");
    flightctl(&[
        "sim",
        "--duration",
        "5",
        "--seed",
        "7",
        "--truth-out",
        h.to_str().unwrap(),
    ]);
    let hp = std::fs::read(&h).unwrap();
    assert_eq!(mp.len(), hp.len(), "same number of ticks");
    assert!(mp == hp, "harness and multi-process trajectories differ");
}

/// The lockstep trajectory does not depend on how the processes wake each other: on the
/// recording split's shared CPU the hand-over the plant measures (the default: it flies blocks
/// with each hand-over and switches between them mid-run), always sleeping on the doorbells
/// (SCHED_BATCH, no spin), always yielding first; the iceoryx2 WaitSet (`QUAD_BELLS=0`); and
/// doorbells after a spin on both CPUs (`QUAD_PIN=off`).
#[test]
fn wake_mechanisms_give_the_same_trajectory() {
    let split = std::thread::available_parallelism().is_ok_and(|n| n.get() >= 2);
    let flight = |tag: &str, env: &[(&str, &str)]| {
        let (dir, s) = fly_run_env(tag, &["--duration", "3", "--seed", "9"], env);
        assert_eq!(s["completed"], true, "{tag}");
        assert_eq!(s["recording_samples_lost"], 0, "{tag}");
        assert_eq!(s["monitor_samples_missed"], 0, "{tag}");
        (std::fs::read(dir.join("truth.bin")).unwrap(), s)
    };
    let (measured, s) = flight("wake-bells", &[]);
    if split {
        // the measurement ran (after 500 ticks, four blocks of 250) and is reported
        let h = &s["handover"];
        assert_eq!(h["source"], "measured", "{h}");
        assert!(h["measurements"].as_u64().unwrap() >= 1, "{h}");
        for k in ["sleep_tick_us", "yield_tick_us"] {
            assert!(h[k].as_f64().is_some_and(|us| us > 0.0), "{h}");
        }
        assert!(
            ["sleep", "yield"].contains(&h["handover"].as_str().unwrap()),
            "{h}"
        );
    }
    let (sleep, s) = flight("wake-sleep", &[("QUAD_HANDOVER", "sleep")]);
    if split {
        assert_eq!(s["handover"]["handover"], "sleep");
        assert_eq!(s["handover"]["source"], "QUAD_HANDOVER");
    }
    let (yielding, _) = flight("wake-yield", &[("QUAD_HANDOVER", "yield")]);
    let (waitset, _) = flight("wake-waitset", &[("QUAD_BELLS", "0")]);
    let (spread, s) = flight("wake-spread", &[("QUAD_PIN", "off")]);
    // no shared CPU, nothing to choose
    assert!(s["handover"].is_null(), "{}", s["handover"]);
    assert!(measured.len() > 1000 * std::mem::size_of::<ipc_types::Truth>());
    assert!(
        measured == sleep,
        "measured and sleeping hand-overs' trajectories differ"
    );
    assert!(
        measured == yielding,
        "measured and yielding hand-overs' trajectories differ"
    );
    assert!(
        measured == waitset,
        "doorbells and WaitSet trajectories differ"
    );
    assert!(
        measured == spread,
        "one-CPU and two-CPU trajectories differ"
    );
}
