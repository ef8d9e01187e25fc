//! Chaos: during a real-time hover, kill -9 random stages on a seeded schedule (ChaCha8). Each
//! run must end without collision, tilt < 15°, every kill answered by a restart, no stale
//! /dev/shm files and no message-version refusal (IncompatibleTypes) on restart. Some
//! schedules also kill the recorder: its MCAP is then readable up to its last second,
//! `rerun rrd verify` passes on what it wrote, and the restarted recorder writes the next
//! segment, whose gap `recording_samples_lost` counts.
//!
//! Default: 2 schedules × 10 s hover (~40 s). The 20-schedule variant is `#[ignore]` (~6 min):
//! `cargo test --release -p integration-tests --test chaos -- --ignored`.

use integration_tests::*;
use ipc_types::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::io::Read;
use std::time::{Duration, Instant};

const HOVER_S: u64 = 10;
/// Hover starts after calibration, spin-up and take-off (~4 s of sim time): kill from 6 s on,
/// up to 1.5 s before the landing.
const FIRST_KILL: u64 = 3000;
const LAST_KILL: u64 = (4 + HOVER_S) * 500 - 750;
/// Ticks (2 ms) of late or missed motor commands one kill may cost: the dead stage's gap until
/// its successor resumes, ~40 ticks on an idle machine and ~280 with a build beside it; 1 s
/// catches a restart that does not resume, which misses every tick after it.
const MAX_MISSED_PER_KILL: u64 = 500;
/// Samples the supervisor's monitor may miss in a run (of ~100,000 it observes).
const MAX_MONITOR_MISSED: u64 = 200;

#[derive(Debug)]
struct Schedule {
    /// (tick, stage) of each stage kill, in order.
    kills: Vec<(u64, &'static str)>,
    /// Tick at which the recorder is killed too.
    recorder: Option<u64>,
}

fn schedule(seed: u64, kill_recorder: bool) -> Schedule {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = rng.random_range(2..=4);
    // at least 1 s between kills, so that each is answered before the next
    let span = LAST_KILL - FIRST_KILL - (n as u64 - 1) * 500;
    let mut offsets: Vec<u64> = (0..n).map(|_| rng.random_range(0..span)).collect();
    offsets.sort();
    let kills = offsets
        .iter()
        .enumerate()
        .map(|(i, o)| {
            (
                FIRST_KILL + o + i as u64 * 500,
                STACK[rng.random_range(0..STACK.len())].name(),
            )
        })
        .collect();
    let recorder = kill_recorder.then(|| rng.random_range(FIRST_KILL..LAST_KILL));
    Schedule { kills, recorder }
}

/// What one chaos run measured (printed for RELIABILITY.md).
#[derive(Debug)]
struct Outcome {
    restarts: usize,
    /// Samples the recording lacks (`recording_samples_lost`), and the monitor's misses.
    recording_lost: u64,
    monitor_missed: u64,
    /// Samples in no segment of the recording (a killed recorder's gap), and that gap's sim
    /// time.
    unrecorded: u64,
    gap_s: f64,
    max_tilt_deg: f64,
    late: u64,
    missed: u64,
    /// What the hypervisor took from this machine's CPUs during the flight, ms.
    stolen_ms: u64,
}

fn fly(seed: u64, kill_recorder: bool) -> Outcome {
    let plan = schedule(seed, kill_recorder);
    let tag = format!("chaos{seed}");
    let out = scratch(&tag);
    let name = pipeline(&tag);
    let (hover, seed1) = (HOVER_S.to_string(), (seed + 1).to_string());
    let mut child = spawn_flightctl_with(
        &[
            "run",
            "--realtime",
            "--duration",
            &hover,
            "--seed",
            &seed1,
            "--pipeline",
            &name,
            "--out",
            out.to_str().unwrap(),
            "--quiet",
        ],
        true,
    );
    // the stages' errors (a refused restart would say so here)
    // (none when QUAD_TEST_LOG_DIR sends them to a file)
    let err = child.take_stderr();
    let errors = std::thread::spawn(move || {
        let mut s = String::new();
        if let Some(mut err) = err {
            let _ = err.read_to_string(&mut s);
        }
        s
    });
    wait_supervisor(&out);
    let steal0 = host_steal_ms();
    let mut events: Vec<(u64, &str)> = plan.kills.clone();
    if let Some(t) = plan.recorder {
        events.push((t, "recorder"));
        events.sort();
    }
    let mut killed = 0;
    let mut recorder_killed_at = None;
    for (at, victim) in &events {
        wait_tick(&name, *at);
        if *victim == "recorder" {
            let pid = processes_of(&name)
                .into_iter()
                .find(|(_, e)| e == "recorder")
                .expect("recorder running")
                .0;
            unsafe { libc::kill(pid, libc::SIGKILL) };
            recorder_killed_at = Some(tick(&name));
            continue;
        }
        // the previous kill was answered: a new instance runs
        let t0 = Instant::now();
        let pid = loop {
            let st = status(&name).expect("status");
            // (the recorder's restarts are not these kills')
            let answered = st["restarts"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|r| r["stage"] != "recorder")
                .count()
                == killed;
            let row = stage_row(&st, victim).expect("stage listed");
            if answered && row["health"] == "running" {
                break row["pid"].as_i64().unwrap() as i32;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(20),
                "seed {seed}: kill {killed} not answered: {st}"
            );
            std::thread::sleep(Duration::from_millis(50));
        };
        unsafe { libc::kill(pid, libc::SIGKILL) };
        killed += 1;
    }
    let ok = child.wait().unwrap().success();
    let stolen_ms = host_steal_ms().saturating_sub(steal0);
    let errors = errors.join().unwrap();
    assert!(ok, "seed {seed} {plan:?}: the run failed:\n{errors}");
    for bad in ["IncompatibleTypes", "version mismatch", "cannot open"] {
        assert!(
            !errors.contains(bad),
            "seed {seed}: {bad} on restart:\n{errors}"
        );
    }
    assert_no_shm(&name);
    let dir = run_dir(&out);
    let s = summary(&dir);
    let m = &s["metrics"];
    assert_eq!(m["collision"], false, "seed {seed} {plan:?}: {m}");
    assert_eq!(m["crash"], false, "seed {seed} {plan:?}: {m}");
    assert_eq!(m["landed"], true, "seed {seed} {plan:?}: {m}");
    let tilt = m["max_tilt_deg"].as_f64().unwrap();
    assert!(tilt < 15.0, "seed {seed} {plan:?}: tilt {tilt}");
    // every kill answered by exactly one restart, of that stage, for that reason
    let all = s["restarts"].as_array().unwrap();
    let (rec, r): (Vec<_>, Vec<_>) = all.iter().partition(|r| r[0] == "recorder");
    assert_eq!(
        rec.len(),
        plan.recorder.is_some() as usize,
        "seed {seed}: {all:?}"
    );
    assert_eq!(r.len(), plan.kills.len(), "seed {seed} {plan:?}: {r:?}");
    for ((_, stage), r) in plan.kills.iter().zip(&r) {
        assert_eq!(r[0], *stage, "seed {seed}: {r:?}");
        assert!(r[2].as_str().unwrap().contains("SIGKILL"), "{r:?}");
    }
    // what no segment of the recording holds (a killed recorder's last chunk and its restart)
    let (mut unrecorded, mut gap_s) = (0, 0.0);
    match recorder_killed_at {
        Some(t) => {
            check_killed_recording(&dir, t as f64 * TICK_S);
            let rec = &s["recording"];
            assert_eq!(rec["segments"].as_array().map(Vec::len), Some(2), "{rec}");
            unrecorded = rec["unrecorded_total"].as_u64().unwrap();
            gap_s = rec["gaps"][0]["unrecorded_s"].as_f64().unwrap();
        }
        None => {
            // the lifecycle topic as recorded shows every exit and restart
            let life = recorded_lifecycle(&dir.join("run.mcap"));
            for (_, stage) in &plan.kills {
                let st = Stage::from_name(stage).unwrap() as u64;
                for ev in [lifecycle::EXIT, lifecycle::RESTART] {
                    assert!(
                        life.iter().any(|e| e.stage == st && e.event == ev),
                        "seed {seed}: lifecycle shows {stage} {}",
                        lifecycle::NAMES[ev as usize]
                    );
                }
            }
        }
    }
    let o = Outcome {
        restarts: r.len(),
        recording_lost: s["recording_samples_lost"].as_u64().unwrap(),
        monitor_missed: s["monitor_samples_missed"].as_u64().unwrap(),
        unrecorded,
        gap_s,
        max_tilt_deg: tilt,
        stolen_ms,
        late: s["late_commands"].as_u64().unwrap_or(0),
        missed: s["missed_commands"].as_u64().unwrap_or(0),
    };
    eprintln!("chaos seed {seed}: {plan:?} -> {o:?}");
    // the recording holds every sample of the stack (a restarted stage resumes where its
    // predecessor stopped) but for a killed recorder's gap, counted in `unrecorded`. The
    // supervisor's monitor, an observer for the metrics, may miss a few samples on a loaded
    // machine while it restarts a stage: bounded.
    if recorder_killed_at.is_none() {
        let recorder = &s["recorder"];
        assert_eq!(
            recorder["lost_total"], 0,
            "seed {seed} {plan:?}: {recorder}"
        );
    }
    assert_eq!(o.recording_lost, unrecorded, "seed {seed} {plan:?}: {o:?}");
    assert!(
        o.monitor_missed <= MAX_MONITOR_MISSED,
        "seed {seed} {plan:?}: {o:?}"
    );
    // a restart costs the plant at most MAX_MISSED_PER_KILL ticks without a fresh command,
    // and the host's steal a tick each 2 ms it took (host_steal_ms)
    let bound = MAX_MISSED_PER_KILL * plan.kills.len() as u64 + o.stolen_ms / 2;
    assert!(
        o.missed <= bound && o.late <= bound,
        "seed {seed} {plan:?}: {} missed and {} late commands, more than {bound} for {} kills and {} ms of host steal",
        o.missed,
        o.late,
        plan.kills.len(),
        o.stolen_ms
    );
    o
}

fn run_schedules(n: u64) {
    let mut total = (0, 0, 0u64, 0.0f64, 0u64, 0u64);
    let (mut recorder_kills, mut unrecorded, mut worst_gap) = (0, 0u64, 0.0f64);
    for seed in 0..n {
        // every other schedule kills the recorder too
        let o = fly(seed, seed % 2 == 1);
        total.0 += 1;
        total.1 += o.restarts;
        total.2 += o.monitor_missed + (o.recording_lost - o.unrecorded);
        total.3 = total.3.max(o.max_tilt_deg);
        total.4 += o.late;
        total.5 += o.missed;
        recorder_kills += (seed % 2 == 1) as u64;
        unrecorded += o.unrecorded;
        worst_gap = worst_gap.max(o.gap_s);
    }
    eprintln!(
        "chaos: {} runs, {} stage kills answered, {} samples lost or missed by the monitor besides the recorder's gaps, {} late and {} missed commands, max tilt {:.1} deg; {recorder_kills} recorder kills restarted into a second segment, {unrecorded} samples in no segment, largest gap {worst_gap:.2} s",
        total.0, total.1, total.2, total.4, total.5, total.3
    );
}

#[test]
fn seeded_kill_9_schedules_in_real_time_keep_the_vehicle_flying() {
    run_schedules(2);
}

/// The long variant: 20 schedules (~6 min).
#[test]
#[ignore]
fn twenty_seeded_kill_9_schedules() {
    run_schedules(20);
}

#[test]
fn schedules_are_seeded_and_spaced() {
    let a = schedule(3, true);
    let b = schedule(3, true);
    assert_eq!(format!("{a:?}"), format!("{b:?}"));
    for s in (0..20).map(|k| schedule(k, false)) {
        assert!((2..=4).contains(&s.kills.len()));
        for w in s.kills.windows(2) {
            assert!(w[1].0 >= w[0].0 + 500, "{s:?}");
        }
        assert!(s
            .kills
            .iter()
            .all(|k| (FIRST_KILL..LAST_KILL + 1).contains(&k.0)));
    }
}
