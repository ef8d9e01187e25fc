//! The write-up's experiments as commands (`flightctl experiment ...`). Each experiment runs on
//! the plant (in-process harness or rigs), prints its numbers, writes PNG figures and returns a
//! report section; `experiment all` runs every one and writes `reports/REPORT.md`.
//!
//! Identification never reads the plant's truth profile: it learns only from sensor samples.

pub mod cli;
pub mod plot;
pub mod report;

// Phases 1–3 (IMU, actuators, attitude estimation)
pub mod attitude;
pub mod identify;
pub mod imu;

// Phases 4–6 (attitude control, height/flow, hover)
pub mod control;
pub mod heightflow;
pub mod hover;

use std::path::PathBuf;

/// What every experiment gets.
#[derive(Debug, Clone)]
pub struct Ctx {
    /// Where figures, per-experiment sections and REPORT.md go.
    pub out_dir: PathBuf,
    /// Plant truth profile the experiment runs against (`course`, `mismatch` or a TOML path):
    /// the world, never read by the stack.
    pub vehicle: String,
    /// Folder with the stack's vehicle.toml and gains.toml.
    pub config_dir: PathBuf,
    /// Shorter runs and fewer seeds (smoke tests).
    pub quick: bool,
    /// Base seed.
    pub seed: u64,
}
