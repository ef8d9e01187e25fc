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
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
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
    format!("{cpu}, {cores} cores, {mem}")
}

pub fn run(config_dir: &Path, quick: bool, out: Option<&Path>) -> Result<Vec<Row>> {
    let mut rows = Vec::new();
    let cfg = StackConfig::load_dir(config_dir)?;
    let n = if quick { 5_000 } else { 50_000 };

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
        "plant step (4 RK4 substeps, sensors)",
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

    // harness: a whole mission
    let hover = if quick { 5.0 } else { 30.0 };
    let spec = RunSpec {
        profile: crate::load_profile("course")?,
        options: PlantOptions {
            seed: 1,
            noise: true,
            rig: Rig::Free,
        },
        config: cfg.with_overrides(&[format!("mission.hover_s={hover}")])?,
        max_ticks: u64::MAX,
    };
    let t0 = Instant::now();
    let tr = fly(&spec, |_, _| {});
    let wall = t0.elapsed().as_secs_f64();
    let sim = tr.truth.len() as f64 * TICK_S;
    rows.push(row(
        "in-process harness",
        format!("{:.0}× real time", sim / wall),
        &format!("{:.0} ticks/s, one core", tr.truth.len() as f64 / wall),
    ));

    // lockstep: plant + constant test stage
    let bins = launcher::bin_dir();
    let ticks = if quick { 2_000 } else { 10_000 };
    let name = format!("bench-{}", std::process::id());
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
        work_dir: std::env::temp_dir(),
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
        format!("{:.0} ticks/s", obs.trace.truth.len() as f64 / wall),
        &format!(
            "{:.0}× real time incl. start-up",
            obs.trace.truth.len() as f64 * TICK_S / wall
        ),
    ));

    // full stack, multi-process, lockstep
    let scratch = std::env::temp_dir().join(format!("quad-bench-{}", std::process::id()));
    for (record, pin_cpu) in [(false, None), (true, None), (true, Some(0))] {
        let opts = RunOptions {
            pipeline: name.clone(),
            clock: Clock::Lockstep,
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
            pin_cpu,
        };
        let (_, s) = launcher::run(&opts)?;
        rows.push(row(
            match (record, pin_cpu) {
                (false, _) => "lockstep full stack, recorder off",
                (true, None) => "lockstep full stack, recorder on",
                (true, Some(_)) => "lockstep full stack, recorder on, pinned to one CPU",
            },
            format!("{:.1}× real time", s.speed),
            &format!(
                "{:.1} s sim in {:.1} s wall (incl. start-up), {} samples lost",
                s.sim_s, s.wall_s, s.samples_lost
            ),
        ));
        if record && pin_cpu.is_none() {
            if let Some(r) = &s.recorder {
                let mcap = r["mcap_bytes"].as_f64().unwrap_or(0.0);
                rows.push(row(
                    "MCAP size",
                    format!("{:.0} kB per sim s", mcap / 1e3 / s.sim_s),
                    "",
                ));
                let cpu = r["cpu_s"].as_f64().unwrap_or(0.0);
                rows.push(row(
                    "recorder CPU",
                    format!("{:.0} % of the run's wall time", 100.0 * cpu / s.wall_s),
                    &format!("{cpu:.2} s CPU"),
                ));
            }
            if let Ok(rd) = std::fs::read_dir(&scratch) {
                for e in rd.flatten() {
                    if let Ok(m) = std::fs::metadata(e.path().join("run.rrd")) {
                        rows.push(row(
                            ".rrd size",
                            format!("{:.0} kB per sim s", m.len() as f64 / 1e3 / s.sim_s),
                            "",
                        ));
                    }
                }
            }
        }
    }
    let _ = std::fs::remove_dir_all(&scratch);

    let mut table = String::from("| measure | value | note |\n|---|---|---|\n");
    for r in &rows {
        table.push_str(&format!("| {} | {} | {} |\n", r.name, r.value, r.note));
    }
    println!("machine: {}\n\n{table}", machine());
    if let Some(path) = out {
        let text = format!(
            "# Benchmarks\n\nMeasured by `flightctl bench` (release build) on: {}.\n\n{table}\n",
            machine()
        );
        std::fs::write(path, text)?;
    }
    Ok(rows)
}
