//! `flightctl bench`: measures, in one run so that ratios hold on a noisy machine, the cost of
//! the plant and the stack per tick, the harness speed, and the lockstep speed of the
//! multi-process pipeline (plant + constant test stage; full stack with and without the
//! recorder). Prints a table and writes it to BENCHMARKS.md with the machine's description.

use crate::harness::{fly, RunSpec, Stack};
use crate::launcher::{self, fly_pipeline, PipelineSpec, RunOptions};
use anyhow::Result;
use ipc_types::*;
use plant::{Plant, PlantOptions, Rig};
use quad_config::StackConfig;
use runtime::Clock;
use std::path::Path;
use std::time::Instant;

pub struct Row {
    pub name: String,
    pub value: String,
    pub note: String,
}

fn row(name: &str, value: String, note: &str) -> Row {
    Row {
        name: name.into(),
        value,
        note: note.into(),
    }
}

/// The real-time tuning the bench compares with the defaults: stages sleep until shortly
/// before their next input is due and poll for it (their outputs' samples loaned meanwhile), the
/// plant polls for the command before it blocks, the plant and stages run under SCHED_FIFO dealt
/// over the CPUs, idle CPUs poll (see [`runtime::RT_TUNED`]).
pub use runtime::RT_TUNED;
/// The tuning before session 16, kept as a "before" row: [`RT_TUNED`] with the chain left to
/// the kernel's placement (`QUAD_RT_PIN=off`) and no samples loaned ahead
/// (`QUAD_LOAN_AHEAD=0`), both at once (BENCHMARKS.md item 41 has each alone). A unit test
/// keeps it [`RT_TUNED`] but for those two. (Session 5's tuning, the row it replaces, is in
/// session 15's table.)
pub const RT_TUNED_BEFORE: &[(&str, &str)] = &[
    ("QUAD_RT_SPIN_US", "400"),
    ("QUAD_RT_PRIORITY", "10"),
    ("QUAD_RT_CPU_LATENCY_US", "0"),
    ("QUAD_RT_PIN", "off"),
    ("QUAD_LOAN_AHEAD", "0"),
];

/// Runs `f` with the environment variables `vars` set (inherited by the processes it starts).
fn with_env<T>(vars: &[(&str, &str)], f: impl FnOnce() -> T) -> T {
    for (k, v) in vars {
        std::env::set_var(k, v);
    }
    let r = f();
    for (k, _) in vars {
        std::env::remove_var(k);
    }
    r
}

/// The 1-minute load average (other builds and sweeps share the machine).
pub fn load() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|t| t.split_whitespace().next().map(String::from))
        .unwrap_or_default()
}

/// The machine: CPU model, cores, memory.
pub fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) }.max(1);
    let mem = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .next()
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|k| k.parse::<f64>().ok())
        })
        .map(|kb| format!("{:.0} GiB", kb / 1048576.0))
        .unwrap_or_default();
    format!("{cpu}, {cores} vCPUs, {mem}, load average {}", load())
}

pub fn run(config_dir: &Path, quick: bool, long: bool, out: Option<&Path>) -> Result<Vec<Row>> {
    let mut rows = Vec::new();
    // the load average as the run starts (at its end the bench's own processes are gone)
    let machine = format!("{} at the start", machine());
    let started = Instant::now();
    let cfg = StackConfig::load_dir(config_dir)?;
    let n = if quick { 5_000 } else { 50_000 };

    // ping-pong between two processes: the raw iceoryx2 baseline and our runtime
    let trips = if quick { 2_000 } else { 20_000 };
    // interleaved in rounds, so that load changes hit all three alike
    let (mut ev, mut poll, mut stage, mut spun) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut bell, mut belled) = (Vec::new(), Vec::new());
    // the stages' placement in the recording split: one CPU, doorbells, no spin
    const ONE_CPU: &[(&str, &str)] = &[("QUAD_PIN_STAGES", "0")];
    for _ in 0..4 {
        ev.extend(pingpong::raw(trips / 4, pingpong::Mode::Event)?);
        poll.extend(pingpong::raw(trips / 4, pingpong::Mode::Poll)?);
        bell.extend(pingpong::raw(trips / 4, pingpong::Mode::Bell)?);
        stage.extend(with_env(NO_SPIN, || {
            pingpong::stage_runtime(trips / 4, true)
        })?);
        spun.extend(pingpong::stage_runtime(trips / 4, false)?);
        belled.extend(with_env(ONE_CPU, || {
            pingpong::stage_runtime(trips / 4, false)
        })?);
    }
    let spun = percentiles_us(&mut spun, true);
    let (bell, belled) = (
        percentiles_us(&mut bell, true),
        percentiles_us(&mut belled, true),
    );
    let (ev, poll, stage) = (
        percentiles_us(&mut ev, true),
        percentiles_us(&mut poll, true),
        percentiles_us(&mut stage, true),
    );
    let note = format!(
        "p50 / p99 / max of round trip / 2, {trips} round trips; the two sides on CPUs 0 and 1"
    );
    rows.push(row(
        "raw iceoryx2 ping-pong, event + WaitSet",
        fmt3(ev),
        &note,
    ));
    rows.push(row("raw iceoryx2 ping-pong, busy-poll", fmt3(poll), &note));
    rows.push(row(
        "raw ping-pong, iceoryx2 samples + futex doorbell, one CPU",
        fmt3(bell),
        &format!(
            "p50 / p99 / max of round trip / 2, {trips} round trips; both sides on CPU 0 (SCHED_BATCH), as the recording split places the stages"
        ),
    ));
    rows.push(row(
        "per hop through the stage runtime",
        fmt3(stage),
        &format!(
            "same wake mechanism (QUAD_SPIN_US=0 QUAD_BELLS=0): Output::publish → Runtime::run wake → quad-stage constant steps and answers; {:.2}× raw p50, {:.2}× raw p99",
            stage[0] / ev[0],
            stage[1] / ev[1]
        ),
    ));
    rows.push(row(
        "per hop through the stage runtime, spin before block",
        fmt3(spun),
        &format!(
            "lockstep default on 2 CPUs: polls its inputs (yielding) up to {} µs, then sleeps on the doorbells; {:.2}× raw event p50, {:.2}× raw busy-poll p50",
            runtime::SPIN_LOCKSTEP_US,
            spun[0] / ev[0],
            spun[0] / poll[0]
        ),
    ));
    rows.push(row(
        "per hop through the stage runtime, doorbells on one CPU",
        fmt3(belled),
        &format!(
            "QUAD_PIN_STAGES=0 (the recording split): no spin, SCHED_BATCH, futex doorbells; {:.2}× raw doorbell p50, {:.2}× raw doorbell p99",
            belled[0] / bell[0],
            belled[1] / bell[1]
        ),
    ));

    // plant alone, at hover, noise on
    let mut p = Plant::new(
        crate::load_profile("course")?,
        PlantOptions {
            seed: 1,
            noise: true,
            rig: Rig::Free,
        },
    );
    let om = p.hover_omega();
    p.place([0.0, 0.0, 1.0], [0.0; 3], [0.0; 3], [om; 4]);
    let pwm = [p.true_pwm_for(om); 4];
    let t0 = Instant::now();
    for i in 0..n {
        if i % 500 == 0 {
            // open loop the vehicle drifts off: put it back before it leaves the room
            p.place([0.0, 0.0, 1.0], [0.0; 3], [0.0; 3], [om; 4]);
        }
        p.step(&pwm);
    }
    assert!(!p.ended(), "the plant must be flying while measured");
    let plant_us = t0.elapsed().as_secs_f64() * 1e6 / n as f64;
    rows.push(row(
        &format!(
            "plant step ({} RK4 substeps, sensors)",
            plant::sim::SUBSTEPS
        ),
        format!("{plant_us:.2} µs/tick"),
        "noise on, at hover",
    ));

    // the five stages in-process
    let mut stack = Stack::new(&cfg);
    let frame = *p.frame();
    let t0 = Instant::now();
    for k in 0..n {
        let mut f = frame;
        f.imu.header = Header::at(k as u64);
        std::hint::black_box(stack.step(&f));
    }
    let stack_us = t0.elapsed().as_secs_f64() * 1e6 / n as f64;
    rows.push(row(
        "stack step (5 stages)",
        format!("{stack_us:.2} µs/tick"),
        "sensors→mixer, one tick",
    ));

    // harness: a whole mission, both variants over the same longer one (a 35 s mission takes
    // ~20 ms: too short to time on a shared VM), best of three each
    let hover = if quick { 5.0 } else { 30.0 };
    let long_hover = if quick { 5.0 } else { 300.0 };
    let long_spec = RunSpec {
        profile: crate::load_profile("course")?,
        options: PlantOptions {
            seed: 1,
            noise: true,
            rig: Rig::Free,
        },
        config: cfg.with_overrides(&[format!("mission.hover_s={long_hover}")])?,
        max_ticks: u64::MAX,
    };
    let best_of_3 = |fly_once: &dyn Fn() -> u64| {
        let (mut ticks, mut wall) = (0u64, f64::INFINITY);
        for _ in 0..3 {
            let t0 = Instant::now();
            let n = fly_once();
            let w = t0.elapsed().as_secs_f64();
            if w < wall {
                (ticks, wall) = (n, w);
            }
        }
        (ticks, wall)
    };
    let (ticks, wall) = best_of_3(&|| fly(&long_spec, |_, _| {}).truth.len() as u64);
    rows.push(row(
        "in-process harness, before: keeping the whole trace",
        format!("{:.0}× real time", ticks as f64 * TICK_S / wall),
        &format!(
            "{:.0} ticks/s, one core (`harness::fly`, what the experiments' figures use), {:.0} s sim, best of 3",
            ticks as f64 / wall,
            ticks as f64 * TICK_S
        ),
    ));
    let (ticks, wall) = best_of_3(&|| {
        let mut n = 0u64;
        let _ = crate::harness::fly_scored(&long_spec, |_, _| n += 1);
        n
    });
    rows.push(row(
        "in-process harness",
        format!("{:.0}× real time", ticks as f64 * TICK_S / wall),
        &format!(
            "{:.0} ticks/s, one core (`harness::fly_scored`: scored as it flies, `flightctl sim`), {:.0} s sim, best of 3",
            ticks as f64 / wall,
            ticks as f64 * TICK_S
        ),
    ));

    // lockstep: plant + constant test stage
    let bins = launcher::bin_dir();
    let ticks = if quick { 2_000 } else { 10_000 };
    let name = format!("bench-{}", std::process::id());
    let scratch = std::env::temp_dir().join(format!("quad-bench-{}", std::process::id()));
    std::fs::create_dir_all(&scratch)?;
    let spec = PipelineSpec {
        pipeline: name.clone(),
        clock: Clock::Lockstep,
        config_dir: config_dir.to_path_buf(),
        bin_dir: bins.clone(),
        stages: vec![(
            Stage::Mixer,
            bins.join("quad-stage"),
            vec!["constant".into(), "--pwm".into(), "0".into()],
        )],
        observers: 1,
        work_dir: scratch.clone(),
        pin_cpu: None,
        plant_args: [
            "--max-ticks",
            &ticks.to_string(),
            "--observers",
            "1",
            "--no-noise",
        ]
        .map(String::from)
        .to_vec(),
        quiet: true,
    };
    let t0 = Instant::now();
    let (obs, _) = fly_pipeline(&spec)?;
    let wall = t0.elapsed().as_secs_f64();
    rows.push(row(
        "lockstep plant + test stage",
        format!("{:.0} ticks/s", obs.ticks as f64 / wall),
        &format!(
            "{:.0}× real time incl. start-up",
            obs.ticks as f64 * TICK_S / wall
        ),
    ));

    // full stack, multi-process, lockstep
    // the "before" rows re-create the earlier defaults, including no default CPU split
    const NO_SPIN: &[(&str, &str)] = &[
        ("QUAD_SPIN_US", "0"),
        ("QUAD_SPIN_OBSERVER_US", "0"),
        ("QUAD_PIN", "off"),
        ("QUAD_BELLS", "0"),
    ];
    const NO_BELLS: &[(&str, &str)] = &[("QUAD_BELLS", "0")];
    const SPLIT_NO_BELLS: &[(&str, &str)] = &[
        ("QUAD_PIN_STAGES", "0"),
        ("QUAD_PIN_OBSERVERS", "1"),
        ("QUAD_BELLS", "0"),
    ];
    const SPLIT: &[(&str, &str)] = &[("QUAD_PIN_STAGES", "0"), ("QUAD_PIN_OBSERVERS", "1")];
    const UNBATCHED: &[(&str, &str)] = &[("QUAD_OBSERVER_BATCH", "0"), ("QUAD_PIN", "off")];
    const NOT_SPLIT: &[(&str, &str)] = &[("QUAD_PIN", "off")];
    // real time: the recorder at the normal policy throughout (before session 13's item 38)
    const RECORDER_RT_NORMAL: &[(&str, &str)] = &[("QUAD_RECORDER_RT_IDLE", "0")];
    // real time: the stages and the plant wake in the WaitSet (before session 14's item 39)
    const RT_NO_BELLS: &[(&str, &str)] = &[("QUAD_RT_BELLS", "0")];
    const WRITERS_NICE_0: &[(&str, &str)] = &[("QUAD_RECORDER_WRITER_NICE", "0")];
    // sessions 9 and 10's changes undone: iceoryx2's files on the disk with its own dead-node
    // cleanups, its 128 expired connections per subscriber, and the plant 64 ticks ahead of the
    // observers at most
    const SESSION_8: &[(&str, &str)] = &[
        ("QUAD_IOX_ROOT", "/tmp/iceoryx2/"),
        ("QUAD_IOX_CLEANUP", "iceoryx2"),
        ("QUAD_IOX_EXPIRED_BUFFER", "128"),
        ("QUAD_OBSERVER_WINDOW", "64"),
    ];
    // on the recording split's shared CPU: always sleep on the doorbells (before session 15's
    // item 40, the hand-over measured by the plant)
    const SLEEP_HANDOVER: &[(&str, &str)] = &[("QUAD_HANDOVER", "sleep")];
    // heightflow woken by every attitude estimate (before session 17's item 43, the due-tick
    // doorbell)
    const EVERY_TICK: &[(&str, &str)] = &[("QUAD_DUE_BELLS", "0")];
    let lockstep_runs: [(&str, bool, Option<usize>, &[(&str, &str)]); 16] = [
        (
            "lockstep full stack, recorder off, before: no spin",
            false,
            None,
            NO_SPIN,
        ),
        (
            "lockstep full stack, recorder on, before: no spin",
            true,
            None,
            NO_SPIN,
        ),
        (
            "lockstep full stack, recorder off, before: observers not batched",
            false,
            None,
            UNBATCHED,
        ),
        (
            "lockstep full stack, recorder on, before: observers not batched",
            true,
            None,
            UNBATCHED,
        ),
        (
            "lockstep full stack, recorder on, before: not split over the CPUs",
            true,
            None,
            NOT_SPLIT,
        ),
        (
            "lockstep full stack, recorder on, before: writer threads at nice 0",
            true,
            None,
            WRITERS_NICE_0,
        ),
        (
            "lockstep full stack, recorder on, before: no doorbells",
            true,
            None,
            NO_BELLS,
        ),
        (
            "lockstep full stack, recorder on, before: iceoryx2 files on the disk, its own cleanups, 128 expired connections, window 64",
            true,
            None,
            SESSION_8,
        ),
        (
            "lockstep full stack, recorder on, before: the hand-over always by sleeping",
            true,
            None,
            SLEEP_HANDOVER,
        ),
        (
            "lockstep full stack, recorder on, before: heightflow woken on every tick",
            true,
            None,
            EVERY_TICK,
        ),
        ("lockstep full stack, recorder off", false, None, &[]),
        ("lockstep full stack, recorder on", true, None, &[]),
        (
            "lockstep full stack, recorder on, pinned to one CPU",
            true,
            Some(0),
            &[],
        ),
        (
            "lockstep full stack, recorder off, stages on CPU 0, observers on CPU 1, before: no doorbells",
            false,
            None,
            SPLIT_NO_BELLS,
        ),
        (
            "lockstep full stack, recorder off, stages on CPU 0, observers on CPU 1",
            false,
            None,
            SPLIT,
        ),
        (
            "lockstep full stack, recorder on, stages on CPU 0, observers on CPU 1",
            true,
            None,
            SPLIT,
        ),
    ];
    let hover_ls = if quick { hover } else { 120.0 };
    // every row flown `rounds` times, the rows interleaved in each round (a load change hits
    // them alike); each row reports its median run. The "before" rows of earlier sessions fly
    // once (their comparisons are in those sessions' tables), so that the bench stays within
    // its 10 minutes on a slow host; the latest change's "before" row flies every round.
    let rounds = if quick { 1 } else { 3 };
    const LATEST_BEFORE: &str = "before: heightflow woken on every tick";
    let every_round = |label: &str| !label.contains(", before: ") || label.ends_with(LATEST_BEFORE);
    struct Flight {
        speed: f64,
        sim_s: f64,
        wall_s: f64,
        startup_s: f64,
        shutdown_s: f64,
        lost: u64,
        recorder: Option<serde_json::Value>,
        rrd_bytes: Option<u64>,
        handover: Option<launcher::HandoverReport>,
    }
    let mut flights: Vec<Vec<Flight>> = lockstep_runs.iter().map(|_| Vec::new()).collect();
    for round in 0..rounds {
        for (i, (label, record, pin_cpu, env)) in lockstep_runs.iter().enumerate() {
            if round > 0 && !every_round(label) {
                continue;
            }
            let opts = RunOptions {
                pipeline: name.clone(),
                clock: Clock::Lockstep,
                seed: 1,
                vehicle: "course".into(),
                noise: true,
                duration: hover_ls,
                out: scratch.clone(),
                config_dir: config_dir.to_path_buf(),
                sets: vec![],
                bin_dir: bins.clone(),
                quiet: true,
                record: *record,
                viewer: None,
                pin_cpu: *pin_cpu,
            };
            let (dir, s) = with_env(env, || launcher::run(&opts))?;
            flights[i].push(Flight {
                speed: s.speed,
                sim_s: s.sim_s,
                wall_s: s.wall_s,
                startup_s: s.startup_s,
                shutdown_s: s.shutdown_s,
                lost: s.samples_lost,
                recorder: s.recorder.clone(),
                rrd_bytes: std::fs::metadata(dir.join("run.rrd")).ok().map(|m| m.len()),
                handover: s.handover.clone(),
            });
        }
    }
    for ((label, ..), mut runs) in lockstep_runs.iter().zip(flights) {
        runs.sort_by(|a, b| a.speed.total_cmp(&b.speed));
        let all: Vec<String> = runs.iter().map(|f| format!("{:.1}", f.speed)).collect();
        let s = &runs[runs.len() / 2];
        rows.push(row(
            label,
            format!("{:.1}× real time", s.speed),
            &format!(
                "{:.1} s sim in {:.2} s wall (incl. start-up {:.0} ms and shutdown {:.0} ms; {:.0} µs per tick), {} samples lost{}{}",
                s.sim_s,
                s.wall_s,
                s.startup_s * 1e3,
                s.shutdown_s * 1e3,
                s.wall_s * 1e6 * TICK_S / s.sim_s.max(1e-9),
                s.lost,
                if runs.len() > 1 {
                    format!("; median of {} interleaved runs ({}×)", runs.len(), all.join(", "))
                } else {
                    String::new()
                },
                match &s.handover {
                    Some(h) => format!("; hand-over {}", h.text()),
                    None => String::new(),
                }
            ),
        ));
        if *label == "lockstep full stack, recorder on" {
            if let Some(r) = &s.recorder {
                let mcap = r["mcap_bytes"].as_f64().unwrap_or(0.0);
                rows.push(row(
                    "MCAP size",
                    format!("{:.0} kB per sim s", mcap / 1e3 / s.sim_s),
                    "",
                ));
                let msgs = r["mcap_messages"].as_f64().unwrap_or(0.0);
                rows.push(row(
                    "recorder throughput",
                    format!(
                        "{:.0} messages/s, {:.2} MB/s",
                        msgs / s.wall_s,
                        mcap / 1e6 / s.wall_s
                    ),
                    &format!(
                        "MCAP, lockstep at {:.1}× real time, {:.0} messages",
                        s.speed, msgs
                    ),
                ));
                let cpu = r["cpu_s"].as_f64().unwrap_or(0.0);
                rows.push(row(
                    "recorder CPU",
                    format!("{:.0} % of the run's wall time", 100.0 * cpu / s.wall_s),
                    &format!("{cpu:.2} s CPU"),
                ));
            }
            if let Some(bytes) = s.rrd_bytes {
                rows.push(row(
                    ".rrd size",
                    format!("{:.0} kB per sim s", bytes as f64 / 1e3 / s.sim_s),
                    "",
                ));
            }
        }
    }

    // real time: sensor→actuator latency measured by the plant, recorder off and on; memory
    let hover_rt = if quick { 1.0 } else { 16.0 };
    std::fs::create_dir_all(&scratch)?;
    let rt_opts = |record: bool, hover: f64| RunOptions {
        pipeline: name.clone(),
        clock: Clock::Realtime,
        seed: 1,
        vehicle: "course".into(),
        noise: true,
        duration: hover,
        out: scratch.clone(),
        config_dir: config_dir.to_path_buf(),
        sets: vec![],
        bin_dir: bins.clone(),
        quiet: true,
        record,
        viewer: None,
        pin_cpu: None,
    };
    let realtime =
        |opts: &RunOptions, tag: &str| -> Result<(launcher::Summary, serde_json::Value)> {
            let stats = scratch.join(format!("plant-{tag}.json"));
            std::env::set_var("QUAD_PLANT_STATS", &stats);
            let r = launcher::run(opts);
            std::env::remove_var("QUAD_PLANT_STATS");
            let (dir, s) = r?;
            let j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&stats)?)?;
            let _ = std::fs::copy(&stats, dir.join("plant.json"));
            Ok((s, j))
        };
    let mut mem = None;
    let note_of = |vars: &[(&str, &str)]| {
        vars.iter()
            .map(|(k, v)| format!("{k}={v}"))
            .collect::<Vec<_>>()
            .join(" ")
    };
    // (label suffix, environment, runs): defaults first, then the tuning before session 16,
    // then the current one; each profile flies recorder off then on (the off row is the on/off
    // reference of the on row). The current tuning, whose p99s the goals judge, and the one
    // before it fly their pairs `RT_TUNED_RUNS` times, interleaved round by round (off, on, …)
    // and report the run of median p99 of each side: one 21 s run's p99 (its ~107th-slowest
    // tick) follows the host's stalls, which hit either side (p99 on/off 0.57–1.72 in single-run
    // tables). (Session 4's real-time "before: observers not batched" row, last in session 15's
    // table, was dropped to keep the bench within its 10 minutes with the tuned "before" row's
    // extra 4 runs: ~1 min longer net; the lockstep rows still compare batching.)
    let profiles: [(&str, &[(&str, &str)], usize); 5] = [
        ("", &[], 1),
        (", before: no doorbells in real time", RT_NO_BELLS, 1),
        (
            ", before: recorder at the normal policy",
            RECORDER_RT_NORMAL,
            1,
        ),
        (
            ", tuned, before: the chain not pinned, no loans ahead",
            RT_TUNED_BEFORE,
            if quick { 1 } else { RT_TUNED_RUNS },
        ),
        (", tuned", RT_TUNED, if quick { 1 } else { RT_TUNED_RUNS }),
    ];
    // the normal-policy profile has no recorder-off row of its own: the defaults' is its reference
    let sides_of = |env: &[(&str, &str)]| -> &'static [bool] {
        if env == RECORDER_RT_NORMAL {
            &[true]
        } else if env == RT_NO_BELLS {
            // compared with the defaults' recorder-off row
            &[false]
        } else {
            &[false, true]
        }
    };
    // flown round by round: a profile of several runs flies one pair a round, interleaved with
    // the others that fly that round (the tuned profile and its "before" row alike)
    let mut flown: Vec<[Vec<RtRun>; 2]> = profiles.iter().map(|_| [vec![], vec![]]).collect();
    let rounds_rt = profiles.iter().map(|p| p.2).max().unwrap_or(1);
    for rep in 0..rounds_rt {
        for (i, (_, env, runs)) in profiles.iter().enumerate() {
            if rep >= *runs {
                continue;
            }
            let plain = env.is_empty();
            for &record in sides_of(env) {
                let hover = if record && long && plain {
                    600.0
                } else {
                    hover_rt
                };
                let sample = record && plain && rep == 0;
                let sampler = sample.then(|| {
                    memory::Sampler::start(
                        &name,
                        std::time::Duration::from_millis(200),
                        std::time::Duration::from_secs(2),
                    )
                });
                let tag = format!("{i}-{record}-{rep}");
                let steal0 = steal_ms();
                let r = with_env(env, || realtime(&rt_opts(record, hover), &tag));
                let steal = steal_ms().zip(steal0).map(|(b, a)| b.saturating_sub(a));
                if let Some(s) = sampler {
                    mem = Some((s.finish(), hover));
                }
                let (s, j) = r?;
                flown[i][record as usize].push(RtRun {
                    summary: s,
                    plant: j,
                    steal,
                });
            }
        }
    }
    let mut reference_p99 = 0.0;
    let mut default_off: Option<[f64; 3]> = None;
    for (i, (suffix, env, _)) in profiles.into_iter().enumerate() {
        let tuned = env.iter().any(|(k, _)| k.starts_with("QUAD_RT_"));
        let plain = env.is_empty();
        let sides = sides_of(env);
        let flown = &flown[i];
        for &record in sides {
            let all = &flown[record as usize];
            let r = RtRun::median_p99(all);
            let p = r.latency();
            let vs_default = match (env == RT_NO_BELLS, default_off) {
                (true, Some(d)) => format!(
                    "; the defaults' (doorbells) p50 {:.2}×, p99 {:.2}× this",
                    d[0] / p[0].max(1e-9),
                    d[1] / p[1].max(1e-9)
                ),
                _ => String::new(),
            };
            if !record && env != RT_NO_BELLS {
                reference_p99 = p[1];
                if plain {
                    default_off = Some(p);
                }
            }
            let l = &r.plant["sensor_to_actuator_us"];
            let label = format!(
                "real-time sensor→actuator, recorder {}{suffix}",
                if record { "on" } else { "off" },
            );
            let of_runs = if all.len() > 1 {
                let p99s: Vec<String> = all
                    .iter()
                    .map(|r| format!("{:.0}", r.latency()[1]))
                    .collect();
                format!(
                    "; median p99 of {} interleaved runs ({} µs)",
                    all.len(),
                    p99s.join(", ")
                )
            } else {
                String::new()
            };
            rows.push(row(
                &label,
                fmt3(p),
                &format!(
                    "IMU of tick k published → command of tick k received by the plant; {} of {} ticks, {} late, {} missed{}{}{}{}{}",
                    l["n"],
                    r.plant["ticks"],
                    r.plant["late"],
                    r.plant["missed"],
                    r.steal
                        .map(|ms| format!("; host steal {ms} ms"))
                        .unwrap_or_default(),
                    of_runs,
                    vs_default,
                    if record {
                        format!("; p99 on/off = {:.2}", p[1] / reference_p99.max(1e-9))
                    } else {
                        String::new()
                    },
                    if tuned {
                        format!("; {}", note_of(env))
                    } else {
                        String::new()
                    }
                ),
            ));
            if record {
                if let Some(rec) = &r.summary.recorder {
                    let cpu = rec["cpu_s"].as_f64().unwrap_or(0.0);
                    rows.push(row(
                        &format!("recorder CPU, real time{suffix}"),
                        format!("{:.0} % of one core", 100.0 * cpu / r.summary.wall_s),
                        &format!("{cpu:.2} s CPU in {:.1} s wall", r.summary.wall_s),
                    ));
                }
            }
        }
    }
    if let Some((m, hover)) = mem {
        for (proc_name, p) in &m.procs {
            rows.push(row(
                &format!("peak RSS {proc_name}"),
                format!("{:.1} MiB", p.hwm_kb as f64 / 1024.0),
                &format!(
                    "VmHWM; RSS {:.1} → {:.1} MiB from {:.0} s to {:.0} s (real time, recorder on, hover {hover:.0} s)",
                    p.rss_start_kb.unwrap_or(0) as f64 / 1024.0,
                    p.rss_end_kb as f64 / 1024.0,
                    p.start_s,
                    p.end_s
                ),
            ));
        }
        rows.push(row(
            "shared memory in use",
            format!("{:.1} MiB", m.shm_bytes_max as f64 / 1048576.0),
            &format!(
                "/dev/shm/{}* (allocated blocks), {} files",
                runtime::prefix_of(&name),
                m.shm_files_max
            ),
        ));
    }

    // restart and swap on a running real-time pipeline
    let ops_dir = scratch.join("ops");
    let _ = std::fs::remove_dir_all(&ops_dir);
    std::fs::create_dir_all(&ops_dir)?;
    let ops = {
        let name = name.clone();
        let dir = ops_dir.clone();
        std::thread::spawn(move || operate(&name, &dir, Stage::Attitude, Stage::Controller))
    };
    let r = launcher::run(&RunOptions {
        out: ops_dir.clone(),
        ..rt_opts(false, if quick { 3.0 } else { 5.0 })
    });
    let restart_ms = ops
        .join()
        .map_err(|_| anyhow::anyhow!("operate panicked"))??;
    let (_, s) = r?;
    rows.push(row(
        "stage restart (attitude)",
        restart_ms.map_or("not seen".into(), |t| format!("{t:.0} ms")),
        "request → SIGTERM → exit → supervisor respawns (20 ms backoff) → first step of the new instance, real time",
    ));
    rows.push(row(
        "stage swap (controller)",
        s.swaps
            .first()
            .map_or("not done".into(), |w| format!("{:.0} ms", w.request_to_handover_ms)),
        "request → shadow started, in step for 50 ticks → hand-over (summary.json swaps[].request_to_handover_ms), real time",
    ));
    let _ = std::fs::remove_dir_all(&scratch);

    let mut table = String::from("| measure | value | note |\n|---|---|---|\n");
    for r in &rows {
        table.push_str(&format!("| {} | {} | {} |\n", r.name, r.value, r.note));
    }
    let took = started.elapsed().as_secs();
    let wall = format!("{} min {} s", took / 60, took % 60);
    println!("machine: {machine}; bench {wall}\n\n{table}");
    if let Some(path) = out {
        let text = format!(
            "# Benchmarks\n\nMeasured by `flightctl bench` (release build, {wall}) on: {machine}.\n\n{table}\n"
        );
        std::fs::write(path, text)?;
    }
    Ok(rows)
}

/// p50, p99 and max of `v` (ns), in µs, halved when `half` (round trip / 2).
pub fn percentiles_us(v: &mut [u64], half: bool) -> [f64; 3] {
    if v.is_empty() {
        return [0.0; 3];
    }
    v.sort_unstable();
    let d = if half { 2e3 } else { 1e3 };
    let q = |p: f64| v[((v.len() as f64 * p).ceil() as usize).clamp(1, v.len()) - 1] as f64 / d;
    [q(0.5), q(0.99), v[v.len() - 1] as f64 / d]
}

/// Runs of the current real-time tuning and of the one before it, recorder off and on each
/// (interleaved, round by round).
const RT_TUNED_RUNS: usize = 3;

/// One real-time flight of the bench: the launcher's summary, the plant's latency statistics
/// and the host's steal over it.
struct RtRun {
    summary: launcher::Summary,
    plant: serde_json::Value,
    steal: Option<u64>,
}

impl RtRun {
    /// p50 / p99 / max sensor→actuator latency, µs.
    fn latency(&self) -> [f64; 3] {
        let l = &self.plant["sensor_to_actuator_us"];
        ["p50", "p99", "max"].map(|k| l[k].as_f64().unwrap_or(0.0))
    }

    /// The run of median p99 (the upper one of an even count).
    fn median_p99(runs: &[RtRun]) -> &RtRun {
        let mut order: Vec<&RtRun> = runs.iter().collect();
        order.sort_by(|a, b| a.latency()[1].total_cmp(&b.latency()[1]));
        order[order.len() / 2]
    }
}

fn fmt3(p: [f64; 3]) -> String {
    format!("{:.1} / {:.1} / {:.0} µs", p[0], p[1], p[2])
}

/// Ping-pong between two processes: raw iceoryx2 (event + WaitSet, or busy-poll) and through
/// the stage runtime (`Output::publish` → `Runtime::run` → the `quad-stage constant` stage).
pub mod pingpong {
    use super::*;
    use iceoryx2::port::listener::Listener;
    use iceoryx2::port::notifier::Notifier;
    use iceoryx2::port::publisher::Publisher;
    use iceoryx2::port::subscriber::Subscriber;
    use iceoryx2::prelude::*;
    use runtime::iceoryx2;
    use runtime::pacing::now_ns;
    use std::time::Duration;

    /// The last sample of a run: the peer exits.
    const STOP: u64 = u64::MAX;

    /// How a side waits for the other's sample.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum Mode {
        /// iceoryx2 event, listener in a WaitSet (what `Runtime::run` does without doorbells).
        Event,
        /// Busy-polling the subscriber.
        Poll,
        /// The runtime's futex doorbells (`runtime::bell`), both sides on CPU 0 under
        /// SCHED_BATCH (the lockstep split's placement of the stages).
        Bell,
    }

    /// Doorbell indices of the two directions.
    const PING: usize = 0;
    const PONG: usize = 1;

    /// Pins the calling thread to CPU 0 under SCHED_BATCH (as the runtime places lockstep
    /// stages that share a CPU).
    fn pin_batch() {
        launcher::pin_to(0);
        unsafe {
            let p = libc::sched_param { sched_priority: 0 };
            libc::sched_setscheduler(0, libc::SCHED_BATCH, &p);
        }
    }

    /// The two sides' CPUs of the event and busy-poll rows: one each, so that every run
    /// measures the same (cross-CPU) path, whatever the scheduler would have chosen.
    const PING_CPU: usize = 0;
    const PONG_CPU: usize = 1;

    struct Ports {
        publisher: Publisher<ipc::Service, RawImu, ()>,
        subscriber: Subscriber<ipc::Service, RawImu, ()>,
        notifier: Notifier<ipc::Service>,
        listener: Listener<ipc::Service>,
    }

    fn ports(node: &Node<ipc::Service>, tx: &str, rx: &str) -> Result<Ports> {
        let e = |e: &dyn std::fmt::Debug| anyhow::anyhow!("{e:?}");
        let svc = |n: &str| -> Result<ServiceName> { n.try_into().map_err(|x| e(&x)) };
        let tx_ps = node
            .service_builder(&svc(tx)?)
            .publish_subscribe::<RawImu>()
            .open_or_create()
            .map_err(|x| e(&x))?;
        let rx_ps = node
            .service_builder(&svc(rx)?)
            .publish_subscribe::<RawImu>()
            .open_or_create()
            .map_err(|x| e(&x))?;
        let tx_ev = node
            .service_builder(&svc(tx)?)
            .event()
            .event_id_max_value(0) // as the runtime's events
            .open_or_create()
            .map_err(|x| e(&x))?;
        let rx_ev = node
            .service_builder(&svc(rx)?)
            .event()
            .event_id_max_value(0) // as the runtime's events
            .open_or_create()
            .map_err(|x| e(&x))?;
        Ok(Ports {
            publisher: tx_ps.publisher_builder().create().map_err(|x| e(&x))?,
            subscriber: rx_ps.subscriber_builder().create().map_err(|x| e(&x))?,
            notifier: tx_ev.notifier_builder().create().map_err(|x| e(&x))?,
            listener: rx_ev.listener_builder().create().map_err(|x| e(&x))?,
        })
    }

    fn node(pipeline: &str) -> Result<Node<ipc::Service>> {
        NodeBuilder::new()
            .config(&runtime::domain_config(pipeline)?)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| anyhow::anyhow!("{e:?}"))
    }

    /// A side's way of waking the other and of waiting.
    struct Side<'a> {
        mode: Mode,
        ports: &'a Ports,
        ws: &'a WaitSet<ipc::Service>,
        bells: Option<runtime::bell::Bells>,
        /// (the bell this side rings, the bell it sleeps on)
        tx: usize,
        rx: usize,
    }

    impl Side<'_> {
        /// Sends `m`, and wakes the other side unless it busy-polls.
        fn send(&self, m: RawImu) -> Result<()> {
            self.ports
                .publisher
                .send_copy(m)
                .map_err(|e| anyhow::anyhow!("{e:?}"))?;
            match (&self.bells, self.mode) {
                (Some(b), _) => b.ring(self.tx),
                (None, Mode::Event) => {
                    self.ports
                        .notifier
                        .notify()
                        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
                }
                _ => {}
            }
            Ok(())
        }

        /// The doorbell count before a drain.
        fn snapshot(&self) -> runtime::bell::Snapshot {
            match &self.bells {
                Some(b) => b.snapshot(&[self.rx]),
                None => Default::default(),
            }
        }

        /// Waits for the next wake-up as `Runtime::run` does.
        fn wait(&self, since: &runtime::bell::Snapshot, timeout: Duration) -> Result<()> {
            match (&self.bells, self.mode) {
                (Some(b), _) => {
                    b.wait_since(&[self.rx], since, timeout.as_nanos() as u64);
                    Ok(())
                }
                (None, Mode::Event) => wait(self.ws, self.ports, timeout),
                _ => {
                    std::hint::spin_loop();
                    Ok(())
                }
            }
        }
    }

    /// Places the calling side (`ping`: the bench's) and opens the doorbells in bell mode.
    fn bells(pipeline: &str, mode: Mode, ping: bool) -> Result<Option<runtime::bell::Bells>> {
        Ok(match mode {
            Mode::Bell => {
                pin_batch();
                Some(runtime::bell::Bells::open(pipeline)?)
            }
            _ => {
                launcher::pin_to(if ping { PING_CPU } else { PONG_CPU });
                None
            }
        })
    }

    /// Waits for the next wake-up as `Runtime::run` does (WaitSet, events consumed in the
    /// callback).
    fn wait(ws: &WaitSet<ipc::Service>, p: &Ports, timeout: Duration) -> Result<()> {
        ws.wait_and_process_once_with_timeout(
            |_| {
                let _ = p.listener.try_wait(|_| {});
                CallbackProgression::Continue
            },
            timeout,
        )
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        Ok(())
    }

    /// The echo side (`flightctl bench-peer`): answers every ping until the STOP sample.
    pub fn pong(pipeline: &str, mode: Mode) -> Result<()> {
        let node = node(pipeline)?;
        let p = ports(&node, "bench/pong", "bench/ping")?;
        let ws = WaitSetBuilder::new()
            .create::<ipc::Service>()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let _g = ws
            .attach_notification(&p.listener)
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let side = Side {
            mode,
            ports: &p,
            ws: &ws,
            bells: bells(pipeline, mode, false)?,
            tx: PONG,
            rx: PING,
        };
        let t0 = std::time::Instant::now();
        loop {
            let since = side.snapshot();
            while let Some(s) = p
                .subscriber
                .receive()
                .map_err(|e| anyhow::anyhow!("{e:?}"))?
            {
                let m = *s.payload();
                if m.header.tick == STOP {
                    return Ok(());
                }
                side.send(m)?;
            }
            if t0.elapsed() > Duration::from_secs(120) {
                anyhow::bail!("bench-peer: no STOP within 120 s");
            }
            side.wait(&since, Duration::from_millis(100))?;
        }
    }

    /// Round trips (ns) of `n` pings to a `flightctl bench-peer` process (this side on a
    /// thread of its own: [`Mode::Bell`] pins it).
    pub fn raw(n: usize, mode: Mode) -> Result<Vec<u64>> {
        std::thread::scope(|s| s.spawn(|| raw_here(n, mode)).join())
            .map_err(|_| anyhow::anyhow!("ping-pong thread panicked"))?
    }

    fn raw_here(n: usize, mode: Mode) -> Result<Vec<u64>> {
        let pipeline = format!("bench-pp-{}", std::process::id());
        runtime::sweep_shm(&pipeline);
        let node = node(&pipeline)?;
        let p = ports(&node, "bench/ping", "bench/pong")?;
        let ws = WaitSetBuilder::new()
            .create::<ipc::Service>()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let _g = ws
            .attach_notification(&p.listener)
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let exe = std::env::current_exe()?;
        let mut child = std::process::Command::new(exe)
            .args(["bench-peer", "--pipeline", &pipeline])
            .args((mode == Mode::Poll).then_some("--poll"))
            .args((mode == Mode::Bell).then_some("--bell"))
            .spawn()?;
        let side = Side {
            mode,
            ports: &p,
            ws: &ws,
            bells: bells(&pipeline, mode, true)?,
            tx: PING,
            rx: PONG,
        };
        let warm = 200;
        let mut rtt = Vec::with_capacity(n);
        let res = (|| -> Result<()> {
            let t_start = std::time::Instant::now();
            for i in 0..(n + warm) as u64 {
                let mut m = RawImu::default();
                m.header.tick = i;
                let mut t = now_ns();
                side.send(m)?;
                'answer: loop {
                    let since = side.snapshot();
                    while let Some(s) = p
                        .subscriber
                        .receive()
                        .map_err(|e| anyhow::anyhow!("{e:?}"))?
                    {
                        if s.payload().header.tick == i {
                            break 'answer;
                        }
                    }
                    if i == 0 && now_ns() - t > 10_000_000 {
                        // the peer is not connected yet
                        side.send(m)?;
                        t = now_ns();
                    }
                    if t_start.elapsed() > Duration::from_secs(60) {
                        anyhow::bail!("ping-pong: no answer");
                    }
                    side.wait(&since, Duration::from_millis(10))?;
                }
                if i >= warm as u64 {
                    rtt.push(now_ns() - t);
                }
            }
            Ok(())
        })();
        let mut m = RawImu::default();
        m.header.tick = STOP;
        let _ = side.send(m);
        let _ = child.wait();
        drop(side);
        drop(_g);
        drop(ws);
        drop(p);
        drop(node);
        runtime::sweep_shm(&pipeline);
        res.map(|_| rtt)
    }

    /// Round trips (ns) through the stage runtime: this process publishes a raw IMU sample
    /// with `Output::publish` and waits in `Runtime::run`; `quad-stage constant` (the shell of
    /// a one-input stage, `single` + `drive`) answers with a motor command.
    /// `cross_cpu`: this side on CPU 0 and the stage on CPU 1 (the event row, as the raw one);
    /// otherwise both are placed by the environment (`QUAD_PIN_STAGES`) or the scheduler.
    pub fn stage_runtime(n: usize, cross_cpu: bool) -> Result<Vec<u64>> {
        // on a thread of its own: the runtime places (pins) the thread that creates it
        std::thread::scope(|s| s.spawn(|| stage_runtime_here(n, cross_cpu)).join())
            .map_err(|_| anyhow::anyhow!("ping-pong thread panicked"))?
    }

    fn stage_runtime_here(n: usize, cross_cpu: bool) -> Result<Vec<u64>> {
        use runtime::{CommonArgs, Next, Runtime};
        let pipeline = format!("bench-rt-{}", std::process::id());
        runtime::sweep_shm(&pipeline);
        let mut cmd = std::process::Command::new(launcher::bin_dir().join("quad-stage"));
        cmd.args(["constant", "--pwm", "0"])
            .env("QUAD_PIPELINE", &pipeline)
            .env("QUAD_CLOCK", "lockstep")
            .env("RUST_LOG", "warn");
        if cross_cpu {
            cmd.env("QUAD_PIN_STAGES", PONG_CPU.to_string());
        }
        let mut child = cmd.spawn()?;
        let warm = 200u64;
        let mut rtt = Vec::with_capacity(n);
        let res = (|| -> Result<()> {
            let mut rt = Runtime::new(
                Stage::Plant,
                &CommonArgs {
                    pipeline: pipeline.clone(),
                    clock: Clock::Lockstep,
                    instance: 0,
                },
            )?;
            if cross_cpu {
                launcher::pin_to(PING_CPU);
            }
            let mut imu = rt.publisher::<RawImu>()?;
            let motor = rt.subscriber::<MotorPwm>(16, 0)?;
            let (mut k, mut sent_at) = (0u64, 0u64);
            let t_start = std::time::Instant::now();
            let total = n as u64 + warm;
            rt.run(&[&motor], Duration::from_millis(10), |_| {
                let mut got = false;
                while let Some(m) = motor.take()? {
                    got |= m.header.tick == k;
                }
                if got {
                    if k >= warm {
                        rtt.push(now_ns() - sent_at);
                    }
                    k += 1;
                    if k == total {
                        return Ok(Next::Stop);
                    }
                }
                if got || now_ns() - sent_at > 10_000_000 {
                    sent_at = now_ns();
                    imu.publish(RawImu {
                        header: Header::at(k),
                        ..Default::default()
                    })?;
                }
                if t_start.elapsed() > Duration::from_secs(60) {
                    anyhow::bail!("runtime ping-pong: no answer");
                }
                Ok(Next::Continue)
            })
        })();
        unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
        let _ = child.wait();
        runtime::sweep_shm(&pipeline);
        res.map(|_| rtt)
    }
}

/// Resident memory of the pipeline's processes (children of this process, and this process:
/// supervisor + monitor) and the domain's shared memory, sampled while a run flies.
pub mod memory {
    use std::collections::BTreeMap;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;
    use std::time::{Duration, Instant};

    #[derive(Debug, Default, Clone)]
    pub struct Proc {
        /// RSS at the first sample at least `settle` into the run, and at the last one, kB.
        pub rss_start_kb: Option<u64>,
        pub rss_end_kb: u64,
        /// Peak resident memory (VmHWM), kB.
        pub hwm_kb: u64,
        pub start_s: f64,
        pub end_s: f64,
    }

    #[derive(Debug, Default)]
    pub struct Report {
        pub procs: BTreeMap<String, Proc>,
        pub shm_bytes_max: u64,
        pub shm_files_max: usize,
    }

    fn status_kb(pid: u32, key: &str) -> Option<u64> {
        let t = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
        t.lines()
            .find(|l| l.starts_with(key))?
            .split_whitespace()
            .nth(1)?
            .parse()
            .ok()
    }

    fn name_of(pid: u32) -> Option<String> {
        let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).ok()?;
        let args: Vec<String> = cmd
            .split(|b| *b == 0)
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        let exe = std::path::Path::new(args.first()?)
            .file_name()?
            .to_string_lossy()
            .into_owned();
        match exe.as_str() {
            "quad-stage" => args.get(1).cloned(),
            "plant" | "recorder" => Some(exe),
            _ => None, // not a process of the pipeline (e.g. the launcher's `git`)
        }
    }

    fn children() -> Vec<u32> {
        let me = std::process::id();
        let Ok(rd) = std::fs::read_dir("/proc") else {
            return vec![];
        };
        rd.flatten()
            .filter_map(|e| e.file_name().to_str()?.parse::<u32>().ok())
            .filter(|pid| {
                std::fs::read_to_string(format!("/proc/{pid}/stat"))
                    .ok()
                    .and_then(|s| {
                        // pid (comm) state ppid ...
                        let rest = &s[s.rfind(')')? + 2..];
                        rest.split_whitespace().nth(1)?.parse::<u32>().ok()
                    })
                    == Some(me)
            })
            .collect()
    }

    /// Bytes (allocated) and count of the domain's files in /dev/shm.
    pub fn shm(pipeline: &str) -> (u64, usize) {
        use std::os::unix::fs::MetadataExt;
        let prefix = runtime::prefix_of(pipeline);
        let mut bytes = 0;
        let mut n = 0;
        if let Ok(rd) = std::fs::read_dir("/dev/shm") {
            for e in rd.flatten() {
                if e.file_name().to_string_lossy().starts_with(&prefix) {
                    if let Ok(m) = e.metadata() {
                        bytes += m.blocks() * 512;
                        n += 1;
                    }
                }
            }
        }
        (bytes, n)
    }

    pub struct Sampler {
        stop: Arc<AtomicBool>,
        handle: std::thread::JoinHandle<Report>,
    }

    impl Sampler {
        /// Samples every `every` until stopped; start values are taken after `settle`.
        pub fn start(pipeline: &str, every: Duration, settle: Duration) -> Sampler {
            let stop = Arc::new(AtomicBool::new(false));
            let pipeline = pipeline.to_string();
            // this process (it hosts the monitor) ran the bench's earlier rows, the harness
            // keeping a whole 306 s trace among them: reset its peak RSS so that VmHWM is this
            // run's (Linux: "5" to clear_refs)
            if let Err(e) = std::fs::write("/proc/self/clear_refs", "5") {
                tracing::warn!("cannot reset this process's peak RSS: {e}");
            }
            let s = stop.clone();
            let handle = std::thread::spawn(move || {
                let mut r = Report::default();
                let t0 = Instant::now();
                while !s.load(Ordering::SeqCst) {
                    let t = t0.elapsed();
                    let mut pids: Vec<(u32, String)> = children()
                        .into_iter()
                        .filter_map(|p| Some((p, name_of(p)?)))
                        .collect();
                    pids.push((
                        std::process::id(),
                        "flightctl (supervisor + monitor)".into(),
                    ));
                    for (pid, name) in pids {
                        let (Some(rss), Some(hwm)) =
                            (status_kb(pid, "VmRSS:"), status_kb(pid, "VmHWM:"))
                        else {
                            continue;
                        };
                        let e = r.procs.entry(name).or_default();
                        if t >= settle && e.rss_start_kb.is_none() {
                            e.rss_start_kb = Some(rss);
                            e.start_s = t.as_secs_f64();
                        }
                        e.rss_end_kb = rss;
                        e.end_s = t.as_secs_f64();
                        e.hwm_kb = e.hwm_kb.max(hwm);
                    }
                    let (b, n) = shm(&pipeline);
                    r.shm_bytes_max = r.shm_bytes_max.max(b);
                    r.shm_files_max = r.shm_files_max.max(n);
                    std::thread::sleep(every);
                }
                r
            });
            Sampler { stop, handle }
        }

        pub fn finish(self) -> Report {
            self.stop.store(true, Ordering::SeqCst);
            self.handle.join().unwrap_or_default()
        }
    }
}

/// Restart and swap times, measured on a running pipeline from another thread: restart =
/// the supervisor's RESTART request (it terminates the stage) → the first step (heartbeat) of
/// the new instance; swap = the supervisor's `request_to_handover_ms`.
fn operate(pipeline: &str, scratch: &Path, restart: Stage, swap: Stage) -> Result<Option<f64>> {
    use ipc_types::control as cmd;
    use runtime::{control, CommonArgs, Runtime};
    use std::time::{Duration, Instant};
    let status = || {
        control::request(
            pipeline,
            ControlRequest {
                command: cmd::STATUS,
                ..Default::default()
            },
            Duration::from_millis(500),
        )
    };
    // the supervisor writes supervisor.json into the run folder once it answers requests
    let t0 = Instant::now();
    let has_marker = || {
        std::fs::read_dir(scratch).is_ok_and(|rd| {
            rd.flatten()
                .any(|e| e.path().join("supervisor.json").exists())
        })
    };
    while !has_marker() || status().is_err() {
        if t0.elapsed() > Duration::from_secs(30) {
            anyhow::bail!("no supervisor in pipeline {pipeline}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(1500));
    let rt = Runtime::new(
        Stage::Monitor,
        &CommonArgs {
            pipeline: pipeline.into(),
            clock: Clock::Realtime,
            instance: 9_000_001,
        },
    )?;
    let life = rt.subscriber::<StageStatus>(64, 0)?;
    while life.take()?.is_some() {}
    let asked = Instant::now();
    let r = control::request(
        pipeline,
        ControlRequest {
            command: cmd::RESTART,
            stage: restart as u64,
            ..Default::default()
        },
        Duration::from_secs(3),
    )?;
    anyhow::ensure!(r.ok != 0, "restart refused: {}", r.text());
    let mut restart_ms = None;
    while asked.elapsed() < Duration::from_secs(10) && restart_ms.is_none() {
        while let Some(m) = life.take()? {
            if m.stage == restart as u64
                && m.event == lifecycle::HEARTBEAT
                && m.header.instance_id >= 1000
                && m.header.instance_id < 2000
            {
                restart_ms = Some(asked.elapsed().as_secs_f64() * 1e3);
            }
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    std::thread::sleep(Duration::from_millis(1000));
    let args = launcher::SwapArgs::default();
    let req = ControlRequest::with_text(cmd::SWAP, swap as u64, &serde_json::to_string(&args)?)
        .ok_or_else(|| anyhow::anyhow!("swap arguments too long"))?;
    let r = control::request(pipeline, req, Duration::from_secs(3))?;
    anyhow::ensure!(r.ok != 0, "swap refused: {}", r.text());
    Ok(restart_ms)
}

/// CPU time the hypervisor took from this machine's CPUs so far (the `steal` column of
/// /proc/stat, all CPUs), ms: a real-time row's tail is the host's when this grows by as much
/// as the tail is long.
fn steal_ms() -> Option<u64> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let cpu = stat.lines().find(|l| l.starts_with("cpu "))?;
    let ticks: u64 = cpu.split_whitespace().nth(8)?.parse().ok()?;
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as u64;
    Some(ticks * 1000 / hz)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The tuned "before" row differs from the tuned profile in the two settings its label
    /// names and nothing else, whatever the profile becomes.
    #[test]
    fn the_tuned_before_row_is_the_tuned_profile_but_for_its_two_changes() {
        let changed = [("QUAD_RT_PIN", "off"), ("QUAD_LOAN_AHEAD", "0")];
        let mut expected: Vec<(&str, &str)> = RT_TUNED
            .iter()
            .copied()
            .filter(|(k, _)| !changed.iter().any(|(c, _)| c == k))
            .chain(changed)
            .collect();
        let mut before = RT_TUNED_BEFORE.to_vec();
        expected.sort();
        before.sort();
        assert_eq!(before, expected);
        assert!(RT_TUNED.contains(&("QUAD_RT_PIN", "chain")));
    }
}
