//! The write-up's experiments as commands (`flightctl experiment ...`). Each experiment runs on
//! the plant (in-process harness or rigs), prints its numbers, writes PNG figures and returns a
//! report section; `experiment all` runs every one and writes `reports/REPORT.md`.
//!
//! Identification never reads the plant's truth profile: it learns only from sensor samples.

pub mod cli;
pub mod inputs;
pub mod plot;
pub mod report;

// Phases 1–3 (IMU, actuators, attitude estimation)
pub mod attitude;
pub mod identify;
pub mod imu;

// Phases 4–6 (attitude control, height/flow, hover)
pub mod control;
pub mod flight;
pub mod heightflow;
pub mod hover;
pub mod mission;
pub mod stepmetrics;

// Beyond the write-up: how far the stack's hold reaches
pub mod fleet;
pub mod robustness;

// Sweeps as lists of flights, on this machine or a Ray cluster
pub mod shard;

use std::path::PathBuf;

/// What every experiment gets.
#[derive(Debug, Clone)]
pub struct Ctx {
    /// Where figures, per-experiment sections and REPORT.md go.
    pub out_dir: PathBuf,
    /// Plant truth profile the experiment runs against (`course`, `mismatch`, `indoor`, `gusty` or a TOML path):
    /// the world, never read by the stack.
    pub vehicle: String,
    /// Folder with the stack's vehicle.toml and gains.toml.
    pub config_dir: PathBuf,
    /// A gains overlay over gains.toml (`--gains FILE`), if any.
    pub gains: Option<PathBuf>,
    /// Shorter runs and fewer seeds (smoke tests).
    pub quick: bool,
    /// Base seed.
    pub seed: u64,
    /// Where the sweeps' flights fly (this machine, or a Ray cluster).
    pub backend: shard::Backend,
}

/// Mean and (population) standard deviation; `(NaN, NaN)` for an empty slice.
pub fn mean_std(x: &[f64]) -> (f64, f64) {
    if x.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = x.len() as f64;
    let m = x.iter().sum::<f64>() / n;
    let v = x.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / n;
    (m, v.sqrt())
}

/// Root mean square; NaN for an empty slice.
pub fn rms(x: &[f64]) -> f64 {
    if x.is_empty() {
        return f64::NAN;
    }
    (x.iter().map(|v| v * v).sum::<f64>() / x.len() as f64).sqrt()
}

/// The stack's configuration of an experiment (`<config_dir>/vehicle.toml` and `gains.toml`).
pub fn stack_config(ctx: &Ctx) -> anyhow::Result<quad_config::StackConfig> {
    let c = quad_config::StackConfig::load_dir(&ctx.config_dir)?;
    match &ctx.gains {
        Some(f) => c.with_overrides(&c.gains_file_overrides(f)?),
        None => Ok(c),
    }
}

/// The plant's world for an experiment (never read by the stack's side of an experiment).
pub fn world(ctx: &Ctx) -> anyhow::Result<plant::Profile> {
    plant::Profile::named(&ctx.vehicle)
}

/// Worker threads for the sweeps: every core.
pub fn workers() -> usize {
    std::thread::available_parallelism().map_or(2, |n| n.get())
}

/// Runs `jobs` on every core, in any order; the results in the jobs' order.
pub fn parallel<J: Sync, R: Send>(
    jobs: &[J],
    msg: &str,
    bar: bool,
    f: impl Fn(&J) -> R + Sync,
) -> Vec<R> {
    let pb = progress(jobs.len() as u64, msg, bar);
    let next = std::sync::atomic::AtomicUsize::new(0);
    let out: std::sync::Mutex<Vec<Option<R>>> =
        std::sync::Mutex::new((0..jobs.len()).map(|_| None).collect());
    std::thread::scope(|sc| {
        for _ in 0..workers() {
            sc.spawn(|| loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let Some(j) = jobs.get(i) else { break };
                let r = f(j);
                out.lock().expect("results")[i] = Some(r);
                pb.inc(1);
            });
        }
    });
    pb.finish_and_clear();
    out.into_inner()
        .expect("results")
        .into_iter()
        .map(|r| r.expect("every job ran"))
        .collect()
}

/// A progress bar for `n` runs labelled `msg` (hidden when `show` is false).
pub fn progress(n: u64, msg: &str, show: bool) -> indicatif::ProgressBar {
    if !show {
        return indicatif::ProgressBar::hidden();
    }
    let pb = indicatif::ProgressBar::new(n);
    pb.set_style(
        indicatif::ProgressStyle::with_template("  {msg:<30} [{bar:30}] {pos}/{len} {elapsed}")
            .expect("template")
            .progress_chars("=> "),
    );
    pb.set_message(msg.to_string());
    pb
}

/// Formats a number with `sig` significant digits (tables).
pub fn sig(x: f64, sig: usize) -> String {
    if !x.is_finite() {
        return format!("{x}");
    }
    if x == 0.0 {
        return "0".into();
    }
    let mag = x.abs().log10().floor() as i32;
    if !(-3..=5).contains(&mag) {
        return format!("{:.*e}", sig.saturating_sub(1), x);
    }
    let dec = (sig as i32 - 1 - mag).max(0) as usize;
    format!("{x:.dec$}")
}
