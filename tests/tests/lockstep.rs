//! Multi-process lockstep with the plant and a test stage that answers each tick with a constant
//! hover command: same seed, bit-identical truth; another seed differs.

use flightctl::launcher::{fly_pipeline, PipelineSpec};
use integration_tests::*;
use ipc_types::*;
use runtime::Clock;

fn constant_run(tag: &str, seed: u64) -> Vec<u8> {
    let name = pipeline(tag);
    let bins = bin_dir();
    let spec = PipelineSpec {
        pipeline: name.clone(),
        clock: Clock::Lockstep,
        config_dir: repo_root().join("config"),
        bin_dir: bins.clone(),
        // 137.5 PWM: a little above hover, so the vehicle lifts off and climbs
        stages: vec![(
            Stage::Mixer,
            bins.join("quad-stage"),
            vec!["constant".into(), "--pwm".into(), "140".into()],
        )],
        observers: 1,
        work_dir: scratch(tag),
        pin_cpu: None,
        plant_args: [
            "--seed",
            &seed.to_string(),
            "--max-ticks",
            "1000",
            "--observers",
            "1",
        ]
        .map(String::from)
        .to_vec(),
        quiet: true,
    };
    let (obs, completed) = fly_pipeline(&spec).expect("pipeline flies");
    assert!(completed);
    assert_no_shm(&name);
    // the monitor streams the ground truth to truth.bin in the work folder
    let bytes = std::fs::read(spec.work_dir.join("truth.bin")).unwrap();
    let t: Vec<Truth> = bytes
        .chunks_exact(std::mem::size_of::<Truth>())
        .map(|c| from_bytes::<Truth>(c).unwrap())
        .collect();
    assert_eq!(t.len() as u64, obs.ticks);
    assert!(t.len() > 500, "ran {} ticks", t.len());
    for (i, s) in t.iter().enumerate() {
        assert_eq!(s.header.tick, i as u64, "no tick lost or repeated");
    }
    assert!(t.iter().any(|s| s.position[2] > 0.01), "140 PWM lifts off");
    assert_eq!(obs.lost, 0);
    bytes
}

#[test]
fn same_seed_is_bit_identical_other_seed_differs() {
    let a = constant_run("ls-a", 11);
    let b = constant_run("ls-b", 11);
    let c = constant_run("ls-c", 12);
    assert_eq!(a.len(), b.len());
    assert!(a == b, "same seed must give bit-identical truth");
    assert!(a != c, "another seed must differ");
}
