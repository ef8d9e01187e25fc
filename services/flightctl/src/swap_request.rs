//! Asking a running pipeline's supervisor for a hot swap (`flightctl swap`, a MAVLink
//! PARAM_SET) and following its status until the hand-over or the failure.

use crate::launcher::{SwapArgs, SwapRecord};
use anyhow::{anyhow, bail, Result};
use ipc_types::*;
use std::time::{Duration, Instant};

fn status(pipeline: &str) -> Result<serde_json::Value> {
    let r = runtime::control::request(
        pipeline,
        ControlRequest {
            command: control::STATUS,
            ..Default::default()
        },
        Duration::from_secs(3),
    )?;
    Ok(serde_json::from_str(&r.text())?)
}

/// Swaps `stage` of `pipeline` for a new instance with `args`; returns the supervisor's record
/// of the hand-over, or why there was none within `timeout`.
pub fn swap(
    pipeline: &str,
    stage: Stage,
    args: &SwapArgs,
    timeout: Duration,
) -> Result<SwapRecord> {
    let before = status(pipeline)?["swaps"].as_array().map_or(0, |a| a.len());
    let req = ControlRequest::with_text(control::SWAP, stage as u64, &serde_json::to_string(args)?)
        .ok_or_else(|| anyhow!("swap arguments too long (1024 bytes at most)"))?;
    let r = runtime::control::request(pipeline, req, Duration::from_secs(3))?;
    if r.ok == 0 {
        bail!("supervisor refused: {}", r.text());
    }
    let t0 = Instant::now();
    loop {
        let v = status(pipeline)?;
        if let Some(rec) = v["swaps"].as_array().and_then(|a| a.get(before)) {
            return Ok(serde_json::from_value(rec.clone())?);
        }
        let shadowing = v["processes"]
            .as_array()
            .is_some_and(|p| p.iter().any(|p| p["health"] == "shadow"));
        if !shadowing && t0.elapsed() > Duration::from_secs(2) {
            bail!(
                "the swap of {} failed (see the supervisor's log; the old instance flies on)",
                stage.name()
            );
        }
        if t0.elapsed() > timeout {
            bail!("no hand-over within {:.0} s", timeout.as_secs_f64());
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}
