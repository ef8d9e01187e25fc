//! Asking a running pipeline's supervisor for a hot swap (`flightctl swap`, a MAVLink
//! PARAM_SET) and following its status until the hand-over or the failure.

use anyhow::{anyhow, bail, Result};
use ipc_types::*;
use serde::{Deserialize, Serialize};
use std::time::{Duration, Instant};

/// Arguments of a swap request (JSON in the control request's text).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct SwapArgs {
    /// The new binary (default: the one the stage runs).
    pub bin: Option<String>,
    /// Configuration overrides for the new instance (on top of the run's).
    #[serde(default)]
    pub sets: Vec<String>,
    /// A Python stage file to run instead (with the supervisor's Python interpreter).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub python: Option<String>,
}

/// One completed hot swap.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SwapRecord {
    pub stage: String,
    /// The first tick the new instance stepped live.
    pub tick: u64,
    pub old_pid: u32,
    pub new_pid: u32,
    pub binary: String,
    /// FNV-1a 64 of the binary file, hex.
    pub binary_hash: String,
    pub sets: Vec<String>,
    /// Wall time from the request to the hand-over (start-up, shadow sync, in-step check).
    pub request_to_handover_ms: f64,
    /// The shadow's comparison with the old instance ("N/M same, max diff ...").
    pub shadow: String,
}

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
