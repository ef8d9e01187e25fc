//! The operation rows: a stage restart and a hot swap on a running real-time pipeline, asked
//! for from another thread as `flightctl restart` and `flightctl swap` would.

use super::table::{row, Row};
use super::{realtime, Bed};
use crate::launcher::{self, RunOptions};
use anyhow::Result;
use ipc_types::*;
use runtime::Clock;
use std::path::Path;

/// Restart and swap on a running real-time pipeline.
pub(super) fn rows(bed: &Bed) -> Result<Vec<Row>> {
    let ops_dir = bed.scratch.join("ops");
    let _ = std::fs::remove_dir_all(&ops_dir);
    std::fs::create_dir_all(&ops_dir)?;
    let ops = {
        let name = bed.name.clone();
        let dir = ops_dir.clone();
        std::thread::spawn(move || operate(&name, &dir, Stage::Attitude, Stage::Controller))
    };
    let r = launcher::run(&RunOptions {
        out: ops_dir.clone(),
        ..realtime::options(bed, false, if bed.quick { 3.0 } else { 5.0 })
    });
    let restart_ms = ops
        .join()
        .map_err(|_| anyhow::anyhow!("operate panicked"))??;
    let (_, s) = r?;
    Ok(vec![
        row(
            "stage restart (attitude)",
            restart_ms.map_or("not seen".into(), |t| format!("{t:.0} ms")),
            "request → SIGTERM → exit → supervisor respawns (20 ms backoff) → first step of the new instance, real time",
        ),
        row(
            "stage swap (controller)",
            s.swaps
                .first()
                .map_or("not done".into(), |w| format!("{:.0} ms", w.request_to_handover_ms)),
            "request → shadow started, in step for 50 ticks → hand-over (summary.json swaps[].request_to_handover_ms), real time",
        ),
    ])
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
