//! End to end in a world that fights back: the harness and the multi-process lockstep pipeline
//! stay bit-identical with every disturbance on, a recorded gusty run replays stage by stage, a
//! flat battery lands the vehicle by itself, the summary reports a hover stuck in ground effect
//! as a failure, a flow dropout is ridden out, and a vehicle identified into a scratch config
//! hovers on it.

use integration_tests::*;
use std::path::{Path, PathBuf};

/// A truth profile: `base`'s built-in text with `edits` applied and `extra` appended, written to
/// `dir`.
fn profile_file(
    dir: &Path,
    name: &str,
    base: &str,
    edits: &[(&str, &str)],
    extra: &str,
) -> PathBuf {
    let mut text = match base {
        "indoor" => plant::profile::INDOOR.to_string(),
        "gusty" => plant::profile::GUSTY.to_string(),
        other => panic!("no built-in profile text `{other}`"),
    };
    for (from, to) in edits {
        assert!(text.contains(from), "{from}");
        text = text.replacen(from, to, 1);
    }
    text.push_str(extra);
    let p = dir.join(format!("{name}.toml"));
    std::fs::write(&p, text).unwrap();
    plant::Profile::named(p.to_str().unwrap()).expect("the test's profile is valid");
    p
}

#[test]
fn harness_is_bit_identical_to_multi_process_with_every_disturbance_on() {
    let (dir, s) = fly_run(
        "world-bits",
        &[
            "--duration",
            "5",
            "--seed",
            "5",
            "--vehicle",
            "gusty",
            "--no-record",
        ],
    );
    assert_eq!(s["completed"], true);
    let mp = std::fs::read(dir.join("truth.bin")).unwrap();
    let h = dir.join("harness-truth.bin");
    flightctl(&[
        "sim",
        "--duration",
        "5",
        "--seed",
        "5",
        "--vehicle",
        "gusty",
        "--truth-out",
        h.to_str().unwrap(),
    ]);
    let hp = std::fs::read(&h).unwrap();
    assert!(mp.len() > 2000 * std::mem::size_of::<ipc_types::Truth>());
    assert_eq!(mp.len(), hp.len(), "same number of ticks");
    assert!(
        mp == hp,
        "harness and multi-process trajectories differ in the gusty world"
    );
}

#[test]
fn every_stage_of_a_recorded_gusty_run_replays_bit_for_bit() {
    let (dir, s) = fly_run(
        "world-replay",
        &["--duration", "10", "--seed", "2", "--vehicle", "gusty"],
    );
    assert_eq!(s["recording_samples_lost"], 0, "{s}");
    assert_eq!(s["monitor_samples_missed"], 0, "{s}");
    let mcap = dir.join("run.mcap");
    for stage in [
        ipc_types::Stage::Sensors,
        ipc_types::Stage::Attitude,
        ipc_types::Stage::Heightflow,
        ipc_types::Stage::Controller,
        ipc_types::Stage::Mixer,
    ] {
        let r = flightctl::replay::replay_stage(&mcap, stage, &[]).unwrap();
        assert!(
            r.divergence.is_none(),
            "{stage:?}: {}",
            r.divergence.unwrap()
        );
        assert!(r.compared > 1000, "{stage:?}: {}", r.compared);
    }
}

#[test]
fn a_battery_that_runs_flat_lands_the_vehicle_by_itself() {
    let dir = scratch("world-flat-profile");
    // a cell at 8 % of its charge: flat within a minute of hover
    let p = profile_file(
        &dir,
        "flat",
        "indoor",
        &[("initial_soc = 1.0", "initial_soc = 0.08")],
        "",
    );
    let (_, s) = fly_run(
        "world-flat",
        &[
            "--duration",
            "300",
            "--seed",
            "3",
            "--vehicle",
            p.to_str().unwrap(),
            "--no-record",
        ],
    );
    let m = &s["metrics"];
    assert_eq!(m["collision"], false, "{m}");
    assert_eq!(m["crash"], false, "{m}");
    assert_eq!(m["landed"], true, "{m}");
    assert_eq!(m["end_reason"], "low_battery", "{m}");
    assert!(m["failure"].is_null(), "{m}");
    let hover = m["hover_s"].as_f64().unwrap();
    assert!(
        hover > 5.0 && hover < 300.0,
        "hovered {hover} s before landing"
    );
    let events = s["flight_events"].as_array().unwrap();
    assert!(
        events
            .iter()
            .any(|e| e[0] == "controller" && e[1] == "low_battery"),
        "{events:?}"
    );
}

#[test]
fn a_hover_held_up_by_ground_effect_is_reported_as_a_failure_not_a_hover() {
    // κ 20 % too high in the config and no thrust trim: the vehicle sits at ~8.5 cm in ground
    // effect for the whole hover phase
    let (_, s) = fly_run(
        "world-ge",
        &[
            "--duration",
            "20",
            "--seed",
            "1",
            "--no-record",
            "--set",
            "vehicle.kappa=4.619e-8",
            "--set",
            "hover.height_ki=0.0",
        ],
    );
    let m = &s["metrics"];
    assert_eq!(m["failure"]["reason"], "off_height", "{m}");
    assert!(m["hover_s"].as_f64().unwrap() < 1.0, "{m}");
    assert!(m["rms_height_tracking_m"].as_f64().unwrap() > 0.3, "{m}");
    // the same error with the thrust trim: a hover at the commanded height, reached within
    // 3 s of the hover's start (the trim takes out 17 % of the thrust the config expects)
    let (_, s) = fly_run(
        "world-ge-trim",
        &[
            "--duration",
            "20",
            "--seed",
            "1",
            "--no-record",
            "--set",
            "vehicle.kappa=4.619e-8",
        ],
    );
    let m = &s["metrics"];
    assert!(m["failure"].is_null(), "{m}");
    assert!(m["hover_s"].as_f64().unwrap() > 17.0, "{m}");
}

#[test]
fn a_two_second_flow_dropout_is_ridden_out() {
    let dir = scratch("world-dropout-profile");
    // 2 s without flow in the middle of the hover (every sample quality 0, as over a texture
    // hole)
    let p = profile_file(
        &dir,
        "dropout",
        "indoor",
        &[],
        "\n[[faults.silent]]\nsensor = \"flow\"\nfrom_s = 15.0\nfor_s = 2.0\n",
    );
    for seed in 1..=4 {
        let out = flightctl(&[
            "sim",
            "--duration",
            "30",
            "--seed",
            &seed.to_string(),
            "--vehicle",
            p.to_str().unwrap(),
        ]);
        let json = &out[..out.rfind('}').unwrap() + 1];
        let m: serde_json::Value = serde_json::from_str(json).unwrap();
        assert_eq!(m["collision"], false, "seed {seed}: {m}");
        assert_eq!(m["end_reason"], "landed", "seed {seed}: {m}");
        assert!(m["failure"].is_null(), "seed {seed}: {m}");
        println!(
            "seed {seed}: 2 s flow dropout, largest distance from the start {:.3} m",
            m["max_horizontal_m"].as_f64().unwrap()
        );
    }
}

#[test]
fn a_vehicle_identified_into_a_scratch_config_hovers_on_it() {
    for profile in ["mismatch", "indoor"] {
        let dir = scratch(&format!("world-identify-{profile}"));
        let cfg = dir.join("config");
        std::fs::create_dir_all(&cfg).unwrap();
        for f in ["vehicle.toml", "gains.toml"] {
            std::fs::copy(repo_root().join("config").join(f), cfg.join(f)).unwrap();
        }
        let before = std::fs::read_to_string(cfg.join("vehicle.toml")).unwrap();
        flightctl(&[
            "experiment",
            "identify",
            "--vehicle",
            profile,
            "--config",
            cfg.to_str().unwrap(),
            "--write-config",
            "--out",
            dir.join("report").to_str().unwrap(),
        ]);
        let after = std::fs::read_to_string(cfg.join("vehicle.toml")).unwrap();
        assert_ne!(before, after, "{profile}: identification rewrote nothing");
        let provenance = after.lines().find(|l| l.starts_with("provenance")).unwrap();
        assert!(
            provenance.contains(&format!("on plant `{profile}`")),
            "{provenance}"
        );
        // the identified file is a valid config, and the stack hovers on it
        let out = flightctl(&[
            "sim",
            "--duration",
            "60",
            "--seed",
            "2",
            "--vehicle",
            profile,
            "--config",
            cfg.to_str().unwrap(),
        ]);
        let json = &out[..out.rfind('}').unwrap() + 1];
        let m: serde_json::Value = serde_json::from_str(json).unwrap();
        assert_eq!(m["collision"], false, "{profile}: {m}");
        assert_eq!(m["end_reason"], "landed", "{profile}: {m}");
        assert!(m["failure"].is_null(), "{profile}: {m}");
        assert!(m["hover_s"].as_f64().unwrap() >= 59.9, "{profile}: {m}");
    }
}
