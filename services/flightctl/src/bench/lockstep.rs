//! The lockstep rows of the multi-process pipeline: the plant with a constant test stage, and
//! the full stack with and without the recorder under each placement and wake-up setting (the
//! "before" rows turn mechanisms of the defaults off by environment variables, to show what
//! they are worth against the defaults in the same run).

use super::table::{row, Row};
use super::{with_env, Bed, Env};
use crate::launcher::{self, fly_pipeline, PipelineSpec};
use anyhow::Result;
use ipc_types::*;
use runtime::Clock;
use std::time::Instant;

pub(super) const NO_SPIN: Env = &[
    ("QUAD_SPIN_US", "0"),
    ("QUAD_SPIN_OBSERVER_US", "0"),
    ("QUAD_PIN", "off"),
    ("QUAD_BELLS", "0"),
];
const NO_BELLS: Env = &[("QUAD_BELLS", "0")];
const SPLIT_NO_BELLS: Env = &[
    ("QUAD_PIN_STAGES", "0"),
    ("QUAD_PIN_OBSERVERS", "1"),
    ("QUAD_BELLS", "0"),
];
const SPLIT: Env = &[("QUAD_PIN_STAGES", "0"), ("QUAD_PIN_OBSERVERS", "1")];
const NOT_SPLIT: Env = &[("QUAD_PIN", "off")];
// on the recording split's shared CPU: always sleep on the doorbells instead of the hand-over
// the plant measures and chooses
const SLEEP_HANDOVER: Env = &[("QUAD_HANDOVER", "sleep")];

/// One full-stack row: its label, whether the recorder runs, the CPU the whole pipeline is
/// pinned to, and the environment it flies in.
struct FullStack {
    label: &'static str,
    record: bool,
    pin_cpu: Option<usize>,
    env: Env,
}

const fn full_stack(
    label: &'static str,
    record: bool,
    pin_cpu: Option<usize>,
    env: Env,
) -> FullStack {
    FullStack {
        label,
        record,
        pin_cpu,
        env,
    }
}

const FULL_STACK: [FullStack; 11] = [
    full_stack(
        "lockstep full stack, recorder off, before: no spin",
        false,
        None,
        NO_SPIN,
    ),
    full_stack(
        "lockstep full stack, recorder on, before: no spin",
        true,
        None,
        NO_SPIN,
    ),
    full_stack(
        "lockstep full stack, recorder on, before: not split over the CPUs",
        true,
        None,
        NOT_SPLIT,
    ),
    full_stack(
        "lockstep full stack, recorder on, before: no doorbells",
        true,
        None,
        NO_BELLS,
    ),
    full_stack(
        "lockstep full stack, recorder on, before: the hand-over always by sleeping",
        true,
        None,
        SLEEP_HANDOVER,
    ),
    full_stack("lockstep full stack, recorder off", false, None, &[]),
    full_stack("lockstep full stack, recorder on", true, None, &[]),
    full_stack(
        "lockstep full stack, recorder on, pinned to one CPU",
        true,
        Some(0),
        &[],
    ),
    full_stack(
        "lockstep full stack, recorder off, stages on CPU 0, observers on CPU 1, before: no doorbells",
        false,
        None,
        SPLIT_NO_BELLS,
    ),
    full_stack(
        "lockstep full stack, recorder off, stages on CPU 0, observers on CPU 1",
        false,
        None,
        SPLIT,
    ),
    full_stack(
        "lockstep full stack, recorder on, stages on CPU 0, observers on CPU 1",
        true,
        None,
        SPLIT,
    ),
];

/// What one lockstep flight of the full stack measured.
struct Flight {
    speed: f64,
    sim_s: f64,
    wall_s: f64,
    startup_s: f64,
    shutdown_s: f64,
    lost: String,
    recorder: Option<serde_json::Value>,
    rrd_bytes: Option<u64>,
    handover: Option<launcher::HandoverReport>,
}

pub(super) fn rows(bed: &Bed) -> Result<Vec<Row>> {
    let mut rows = vec![test_stage(bed)?];
    for (run, flights) in FULL_STACK.iter().zip(fly_full_stack(bed)?) {
        rows.extend(full_stack_rows(run.label, flights));
    }
    Ok(rows)
}

/// Lockstep: plant + constant test stage.
fn test_stage(bed: &Bed) -> Result<Row> {
    let ticks = if bed.quick { 2_000 } else { 10_000 };
    let spec = PipelineSpec {
        pipeline: bed.name.clone(),
        clock: Clock::Lockstep,
        config_dir: bed.config_dir.clone(),
        bin_dir: bed.bins.clone(),
        stages: vec![(
            Stage::Mixer,
            bed.bins.join("quad-stage"),
            vec!["constant".into(), "--pwm".into(), "0".into()],
        )],
        observers: 1,
        work_dir: bed.scratch.clone(),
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
    Ok(row(
        "lockstep plant + test stage",
        format!("{:.0} ticks/s", obs.ticks as f64 / wall),
        &format!(
            "{:.0}× real time incl. start-up",
            obs.ticks as f64 * TICK_S / wall
        ),
    ))
}

/// Full stack, multi-process, lockstep: every row flown `rounds` times, the rows interleaved in
/// each round (a load change hits them alike). The "before" rows fly once, so that the
/// bench stays within its 10 minutes on a slow host.
fn fly_full_stack(bed: &Bed) -> Result<Vec<Vec<Flight>>> {
    let hover = if bed.quick { 5.0 } else { 120.0 };
    let rounds = if bed.quick { 1 } else { 3 };
    let every_round = |label: &str| !label.contains(", before: ");
    let mut flights: Vec<Vec<Flight>> = FULL_STACK.iter().map(|_| Vec::new()).collect();
    for round in 0..rounds {
        for (i, run) in FULL_STACK.iter().enumerate() {
            if round > 0 && !every_round(run.label) {
                continue;
            }
            let opts = bed.options(Clock::Lockstep, run.record, hover, run.pin_cpu);
            let (dir, s) = with_env(run.env, || launcher::run(&opts))?;
            flights[i].push(Flight {
                speed: s.speed,
                sim_s: s.sim_s,
                wall_s: s.wall_s,
                startup_s: s.startup_s,
                shutdown_s: s.shutdown_s,
                lost: match s.recording_samples_lost {
                    Some(n) => format!("{n} samples lost from the recording, "),
                    None => String::new(),
                } + &format!("{} missed by the monitor", s.monitor_samples_missed),
                recorder: s.recorder.clone(),
                rrd_bytes: std::fs::metadata(dir.join("run.rrd")).ok().map(|m| m.len()),
                handover: s.handover.clone(),
            });
        }
    }
    Ok(flights)
}

/// The row of one full-stack setting (its median run), and for the default recording one the
/// recorder's rows.
fn full_stack_rows(label: &str, mut runs: Vec<Flight>) -> Vec<Row> {
    runs.sort_by(|a, b| a.speed.total_cmp(&b.speed));
    let all: Vec<String> = runs.iter().map(|f| format!("{:.1}", f.speed)).collect();
    let s = &runs[runs.len() / 2];
    let mut rows = vec![row(
        label,
        format!("{:.1}× real time", s.speed),
        &format!(
            "{:.1} s sim in {:.2} s wall (incl. start-up {:.0} ms and shutdown {:.0} ms; {:.0} µs per tick), {}{}{}",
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
    )];
    if label == "lockstep full stack, recorder on" {
        rows.extend(recorder_rows(s));
    }
    rows
}

/// The recorder's output size, throughput and CPU in a lockstep flight.
fn recorder_rows(s: &Flight) -> Vec<Row> {
    let mut rows = Vec::new();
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
    rows
}
