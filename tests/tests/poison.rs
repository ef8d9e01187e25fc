//! Poisoned messages: during a real-time hover, `quad-stage poison` publishes NaN, ±Inf and
//! absurd values into each input topic in turn, beside the real writer. Every consumer rejects
//! them (counted in its lifecycle events, REJECTED_INPUT logged once per burst), holds its last
//! good state, and the vehicle survives. The Python attitude stage (examples/python/attitude.py)
//! rejects its poisoned inputs as the Rust one does.

use integration_tests::*;
use ipc_types::*;
use std::collections::BTreeMap;
use std::process::Command;

/// Input topics and their consumers; `true` when the topic is the consumer's primary input
/// (every sample is stepped on, so every poisoned one must be rejected; a secondary sample can
/// be superseded by a newer one before it is used, and then needs no rejection).
const INPUTS: [(&str, &[(Stage, bool)]); 7] = [
    ("quad/raw_imu", &[(Stage::Sensors, true)]),
    ("quad/range", &[(Stage::Heightflow, false)]),
    ("quad/flow", &[(Stage::Heightflow, false)]),
    ("quad/imu", &[(Stage::Attitude, true)]),
    (
        "quad/attitude",
        &[
            (Stage::Heightflow, true),
            (Stage::Controller, true),
            (Stage::Mixer, true), // drained fully in real time (the failsafe's attitude)
        ],
    ),
    ("quad/height", &[(Stage::Controller, false)]),
    ("quad/thrust_moments", &[(Stage::Mixer, true)]),
];

/// One round of poison (every f64 field of the topic with every bad value); its report.
fn poison(name: &str, topic: &str) -> serde_json::Value {
    let out = Command::new(bin_dir().join("quad-stage"))
        .args(["poison", "--topic", topic])
        .args(["--period-ms", "15"])
        .env("QUAD_PIPELINE", name)
        .env("QUAD_CLOCK", "realtime")
        .env("RUST_LOG", "error")
        .output()
        .expect("poison runs");
    assert!(
        out.status.success(),
        "poison {topic}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("poison report")
}

/// One test at a time: two real-time flights must not share the two CPUs.
static ONE: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn poisoned_inputs_are_rejected_and_the_vehicle_survives() {
    let _one = ONE.lock().unwrap_or_else(|e| e.into_inner());
    let out = scratch("poison");
    let name = pipeline("poison");
    let mut child = spawn_flightctl(&[
        "run",
        "--realtime",
        "--duration",
        "16",
        "--pipeline",
        &name,
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ]);
    wait_supervisor(&out);
    wait_tick(&name, 3000); // hovering
    let mut invalid: BTreeMap<&str, u64> = BTreeMap::new();
    // each topic in turn, then the actuator command (its consumer is the plant: the motors
    // clamp and count what they get)
    for (topic, _) in INPUTS.iter().chain([("quad/motor_pwm", &[][..])].iter()) {
        let r = poison(&name, topic);
        eprintln!("{r}");
        let fields = r["fields"].as_array().unwrap().len();
        assert_eq!(r["published"].as_u64().unwrap() as usize, fields * 5);
        invalid.insert(topic, r["invalid"].as_u64().unwrap());
    }
    let t_poisoned = tick(&name);
    assert!(child.wait().unwrap().success(), "the run completes");
    let dir = run_dir(&out);
    let s = summary(&dir);
    let m = &s["metrics"];
    assert_eq!(m["collision"], false, "{m}");
    assert_eq!(m["crash"], false, "{m}");
    assert_eq!(m["landed"], true, "{m}");
    assert!(m["max_tilt_deg"].as_f64().unwrap() < 15.0, "{m}");
    // the poison stays out of the run's metrics (the monitor keeps valid samples only)
    for k in ["rms_roll_deg", "rms_height_m", "rms_vxy_m_s"] {
        assert!(m[k].as_f64().is_some_and(f64::is_finite), "{k}: {m}");
    }
    assert!(
        s["restarts"].as_array().unwrap().is_empty(),
        "no stage died of poison: {}",
        s["restarts"]
    );
    assert!(
        s["metrics"]["ticks"].as_u64().unwrap() > t_poisoned,
        "flew on after the poison"
    );
    // rejection counts as the stages report them (heartbeats and events carry `rejected`)
    let life = recorded_lifecycle(&dir.join("run.mcap"));
    let rejected = |st: Stage| {
        life.iter()
            .filter(|e| e.stage == st as u64 && e.header.instance_id < 9_000_000)
            .map(|e| e.rejected)
            .max()
            .unwrap_or(0)
    };
    let events = |st: Stage| {
        life.iter()
            .filter(|e| e.stage == st as u64 && e.event == lifecycle::REJECTED_INPUT)
            .map(|e| e.text())
            .collect::<Vec<_>>()
    };
    for st in [
        Stage::Sensors,
        Stage::Attitude,
        Stage::Heightflow,
        Stage::Controller,
        Stage::Mixer,
    ] {
        let (mut must, mut may) = (0, 0);
        for (topic, consumers) in INPUTS {
            for (c, primary) in consumers {
                if *c == st {
                    assert!(invalid[topic] > 0, "{topic}: some poison fails validate()");
                    may += invalid[topic];
                    if *primary {
                        must += invalid[topic];
                    }
                }
            }
        }
        let n = rejected(st);
        eprintln!(
            "{}: rejected {n} (must {must}, at most {may}); events {:?}",
            st.name(),
            events(st)
        );
        // a poisoned copy is stamped with the writer's due tick after next and sent at once,
        // a period ahead of the real sample of that tick; one the injector sends a period late
        // (descheduled that long) is dropped by the consumer as a repeat, never stepped: up to
        // a tenth may go that way
        let least = must - must / 10;
        assert!(
            n >= least && n <= may,
            "{}: rejected {n}, expected {least}..={may} (must {must})",
            st.name()
        );
        // logged once per burst, not once per sample
        let ev = events(st);
        assert!(!ev.is_empty(), "{}: REJECTED_INPUT events", st.name());
        assert!(
            ev.len() < 16,
            "{}: {} events for {n} rejections",
            st.name(),
            ev.len()
        );
    }
    // the real mixer never sent an out-of-range PWM
    let read = recording::read_messages(&dir.join("run.mcap")).unwrap();
    for p in recording::topic::<MotorPwm>(&read.messages).unwrap() {
        if p.header.instance_id < 9_000_000 {
            assert!(
                p.pwm.iter().all(|x| (0.0..=255.0).contains(x)),
                "pwm {:?} at tick {}",
                p.pwm,
                p.header.tick
            );
        }
    }
    assert_no_shm(&name);
}

#[test]
fn the_python_attitude_stage_rejects_poisoned_imu_samples_and_the_vehicle_survives() {
    let _one = ONE.lock().unwrap_or_else(|e| e.into_inner());
    std::env::set_var("QUAD_PY", python());
    let out = scratch("poison-py");
    let name = pipeline("poison-py");
    let stage = format!(
        "attitude={}",
        repo_root().join("examples/python/attitude.py").display()
    );
    let mut child = spawn_flightctl(&[
        "run",
        "--realtime",
        "--duration",
        "12",
        "--pipeline",
        &name,
        "--out",
        out.to_str().unwrap(),
        "--quiet",
        "--stage-python",
        &stage,
    ]);
    wait_supervisor(&out);
    wait_tick(&name, 3000); // hovering
    let r = poison(&name, "quad/imu");
    eprintln!("{r}");
    let invalid = r["invalid"].as_u64().unwrap();
    assert!(invalid > 0, "some poison fails validate()");
    assert!(child.wait().unwrap().success(), "the run completes");
    let dir = run_dir(&out);
    let s = summary(&dir);
    let m = &s["metrics"];
    assert_eq!(m["crash"], false, "{m}");
    assert_eq!(m["landed"], true, "{m}");
    assert!(
        s["restarts"].as_array().unwrap().is_empty(),
        "the Python stage did not die of poison: {}",
        s["restarts"]
    );
    let life = recorded_lifecycle(&dir.join("run.mcap"));
    let ours =
        |e: &&StageStatus| e.stage == Stage::Attitude as u64 && e.header.instance_id < 9_000_000;
    let n = life
        .iter()
        .filter(ours)
        .map(|e| e.rejected)
        .max()
        .unwrap_or(0);
    let ev: Vec<String> = life
        .iter()
        .filter(ours)
        .filter(|e| e.event == lifecycle::REJECTED_INPUT)
        .map(|e| e.text())
        .collect();
    eprintln!("python attitude: rejected {n} of {invalid} invalid; events {ev:?}");
    // (up to a tenth may come a period late: see above)
    assert!(
        n >= invalid - invalid / 10 && n <= invalid,
        "rejected {n}, expected {}..={invalid}",
        invalid - invalid / 10
    );
    assert!(!ev.is_empty() && ev.len() < 16, "{ev:?}");
    assert!(ev.iter().all(|t| t.starts_with("quad/imu: ")), "{ev:?}");
    // the start event names the interpreter: it was the Python stage
    assert!(life
        .iter()
        .filter(ours)
        .any(|e| e.event == lifecycle::START && e.text().contains("python")));
    assert_no_shm(&name);
}
