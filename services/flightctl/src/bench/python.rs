//! The rows of a stage written in Python (examples/python/attitude.py) beside the Rust
//! attitude stage, flown in the same bench run and interleaved: one hop through the stage, the
//! lockstep full stack, real-time sensor→actuator, each in both wake-up modes the Python driver
//! joins: the pipeline's futex doorbells (the default) and the iceoryx2 events (`QUAD_BELLS=0`).

use super::pingpong::through_stage;
use super::table::{fmt3, percentiles_us, row, Row};
use super::{realtime, with_env, Bed, Env};
use crate::launcher;
use anyhow::{bail, Result};
use ipc_types::*;
use runtime::Clock;
use std::path::PathBuf;
use std::process::Command;

const NO_BELLS: Env = &[("QUAD_BELLS", "0")];

/// The example Python stage of the source tree.
fn example() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../examples/python/attitude.py")
}

/// The venv's Python, or why the Python rows cannot be measured here.
fn interpreter() -> std::result::Result<PathBuf, String> {
    let py = launcher::python::interpreter().map_err(|e| format!("not measured: {e:#}"))?;
    let ok = Command::new(&py)
        .args(["-c", "import iceoryx2"])
        .output()
        .is_ok_and(|o| o.status.success());
    match ok {
        true => Ok(py),
        false => Err(format!(
            "not measured: {} has no iceoryx2 (make the venv with `{}`)",
            py.display(),
            launcher::python::SETUP
        )),
    }
}

/// The wake-up modes a Python stage flies in: the pipeline's default (futex doorbells) and the
/// iceoryx2 events (`QUAD_BELLS=0`), each with the Rust stage beside it.
const MODES: [(&str, Env); 2] = [("doorbells", &[]), ("events (QUAD_BELLS=0)", NO_BELLS)];

pub(super) fn rows(bed: &Bed) -> Result<Vec<Row>> {
    let interp = match interpreter() {
        Ok(py) => py,
        Err(why) => return Ok(vec![row("Python attitude stage", why, "")]),
    };
    let mut rows = Vec::new();
    // one hop: this process sends a calibrated IMU sample, the stage answers with its estimate
    let trips = if bed.quick { 500 } else { 4_000 };
    for (mode, env) in MODES {
        let (mut rust, mut py) = (Vec::new(), Vec::new());
        for _ in 0..2 {
            rust.extend(with_env(env, || hop(bed, trips / 2, None))?);
            py.extend(with_env(env, || hop(bed, trips / 2, Some(&interp)))?);
        }
        let note = format!(
            "p50 / p99 / max of round trip / 2, {trips} round trips: IMU sample out, attitude estimate back; {mode}"
        );
        for (who, v) in [("Rust", &mut rust), ("Python", &mut py)] {
            rows.push(row(
                &format!("per hop through the attitude stage, {who}, {mode}"),
                fmt3(percentiles_us(v, true)),
                &note,
            ));
        }
    }
    // lockstep, the whole stack, recorder off
    let hover = if bed.quick { 3.0 } else { 30.0 };
    let rounds = if bed.quick { 1 } else { 2 };
    for (mode, env) in MODES {
        let (mut rust, mut py) = (Vec::new(), Vec::new());
        for _ in 0..rounds {
            for python in [false, true] {
                let mut opts = bed.options(Clock::Lockstep, false, hover, None);
                if python {
                    opts.python_stages = vec![(Stage::Attitude, example())];
                }
                let (_, s) = with_env(env, || launcher::run(&opts))?;
                if s.monitor_samples_missed != 0 {
                    bail!(
                        "the monitor of a lockstep run missed {} samples",
                        s.monitor_samples_missed
                    );
                }
                if python { &mut py } else { &mut rust }.push(s.speed);
            }
        }
        let best = |v: &[f64]| v.iter().copied().fold(0.0, f64::max);
        let note =
            format!("best of {rounds}: {hover:.0} s hover, recorder off, {mode}, interleaved");
        for (who, v) in [("Rust", &rust), ("Python", &py)] {
            rows.push(row(
                &format!("lockstep full stack, {who} attitude stage, {mode}"),
                format!("{:.1}× real time", best(v)),
                &note,
            ));
        }
    }
    // real time: sensor→actuator as the plant measures it
    let hover = if bed.quick { 1.0 } else { 10.0 };
    for (mode, env) in MODES {
        let mut lat = Vec::new();
        for python in [false, true] {
            let mut opts = realtime::options(bed, false, hover);
            if python {
                opts.python_stages = vec![(Stage::Attitude, example())];
            }
            let tag = if python { "python" } else { "rust" };
            let (_, stats) = with_env(env, || realtime::fly(bed, &opts, tag))?;
            let l = &stats["sensor_to_actuator_us"];
            lat.push(["p50", "p99", "max"].map(|k| l[k].as_f64().unwrap_or(0.0)));
        }
        let note = format!(
            "p50 / p99 / max, {hover:.0} s hover, recorder off, {mode}, defaults otherwise"
        );
        for (who, l) in [("Rust", lat[0]), ("Python", lat[1])] {
            rows.push(row(
                &format!("real-time sensor→actuator, {who} attitude stage, {mode}"),
                fmt3(l),
                &note,
            ));
        }
    }
    Ok(rows)
}

/// Round trips (ns) through an attitude stage, the Rust one or the Python example, in a
/// pipeline of its own.
fn hop(bed: &Bed, n: usize, python: Option<&PathBuf>) -> Result<Vec<u64>> {
    std::thread::scope(|s| s.spawn(|| hop_here(bed, n, python)).join())
        .map_err(|_| anyhow::anyhow!("ping-pong thread panicked"))?
}

fn hop_here(bed: &Bed, n: usize, python: Option<&PathBuf>) -> Result<Vec<u64>> {
    let pipeline = format!("bench-py-{}", std::process::id());
    let mut cmd = if let Some(py) = python {
        let mut c = Command::new(py);
        c.arg(example());
        c
    } else {
        Command::new(bed.bins.join("quad-stage"))
    };
    cmd.arg("attitude").env("QUAD_CONFIG", &bed.config_dir);
    through_stage::<ImuCal, AttitudeEst>(&pipeline, cmd, n, Stage::Sensors, false, |k| ImuCal {
        header: Header::at(k),
        accel: [0.0, 0.0, 9.81],
        ..Default::default()
    })
}
