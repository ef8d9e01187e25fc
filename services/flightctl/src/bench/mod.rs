//! `flightctl bench`: measures, in one run so that ratios hold on a noisy machine, the cost of
//! the plant and the stack per tick, the harness speed, and the lockstep speed of the
//! multi-process pipeline (plant + constant test stage; full stack with and without the
//! recorder). Prints a table and writes it to BENCHMARKS.md with the machine's description.
//!
//! Each group of rows has its module: one hop between processes (`hop`, over `pingpong`), the
//! in-process step and harness (`harness`), lockstep pipelines (`lockstep`), real time
//! (`realtime`, with `memory`), a stage written in Python beside the Rust one (`python`), and
//! restart and swap (`ops`); `table` formats them.

mod ab;
mod harness;
mod hop;
mod lockstep;
pub mod memory;
mod ops;
pub mod pingpong;
mod python;
mod realtime;
mod table;

pub use realtime::{BusyLoops, RT_TUNED_BEFORE};
pub use table::{percentiles_us, Row};

use crate::launcher::{self, RunOptions};
use anyhow::Result;
use quad_config::StackConfig;
use runtime::Clock;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The real-time tuning the bench compares with the defaults: stages sleep until shortly
/// before their next input is due and poll for it (their outputs' samples loaned meanwhile), the
/// plant polls for the command before it blocks, the plant and stages run under SCHED_FIFO dealt
/// over the CPUs, idle CPUs poll (see [`runtime::RT_TUNED`]).
pub use runtime::RT_TUNED;

/// Environment variables a row flies with.
type Env = &'static [(&'static str, &'static str)];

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

/// Where the bench flies its multi-process pipelines: one pipeline name, a scratch folder for
/// the run folders, the binaries and the configuration.
struct Bed {
    name: String,
    scratch: PathBuf,
    bins: PathBuf,
    config_dir: PathBuf,
    /// Shorter runs (`--quick`).
    quick: bool,
    /// The long real-time recording run (`--long`).
    long: bool,
}

impl Bed {
    /// A run of the course vehicle (seed 1, noise on) into the scratch folder.
    fn options(
        &self,
        clock: Clock,
        record: bool,
        duration: f64,
        pin_cpu: Option<usize>,
    ) -> RunOptions {
        RunOptions {
            pipeline: self.name.clone(),
            clock,
            seed: 1,
            vehicle: "course".into(),
            noise: true,
            duration,
            out: self.scratch.clone(),
            config_dir: self.config_dir.clone(),
            sets: vec![],
            bin_dir: self.bins.clone(),
            quiet: true,
            record,
            viewer: None,
            pin_cpu,
            mavlink: None,
            python_stages: vec![],
        }
    }
}

/// The bench bed of this process.
fn bed(config_dir: &Path, quick: bool, long: bool) -> Bed {
    Bed {
        name: format!("bench-{}", std::process::id()),
        scratch: std::env::temp_dir().join(format!("quad-bench-{}", std::process::id())),
        bins: launcher::bin_dir(),
        config_dir: config_dir.to_path_buf(),
        quick,
        long,
    }
}

/// Measures `rows` on a fresh bed (its scratch folder removed after, whatever happened), then
/// prints the table with the machine it ran on and writes it to `out`.
fn measure(
    config_dir: &Path,
    quick: bool,
    long: bool,
    out: Option<&Path>,
    rows: impl FnOnce(&Bed) -> Result<Vec<Row>>,
) -> Result<Vec<Row>> {
    // the load average as the run starts (at its end the bench's own processes are gone)
    let machine = format!("{} at the start", machine());
    let started = Instant::now();
    let bed = bed(config_dir, quick, long);
    std::fs::create_dir_all(&bed.scratch)?;
    let rows = rows(&bed);
    let _ = std::fs::remove_dir_all(&bed.scratch);
    let rows = rows?;
    table::publish(&rows, &machine, started.elapsed().as_secs(), out)?;
    Ok(rows)
}

/// `flightctl bench --against DIR`: this build's in-process rows (the plant and stack steps, the
/// harness), then this build and the one in DIR (its release folder) side by side in the same
/// run: the scored harness and the lockstep full stack with the recorder ([`ab`]).
pub fn run_against(
    config_dir: &Path,
    other: &Path,
    quick: bool,
    out: Option<&Path>,
) -> Result<Vec<Row>> {
    ab::check(other)?;
    measure(config_dir, quick, false, out, |bed| {
        let mut rows = harness::rows(&StackConfig::load_dir(config_dir)?, quick)?;
        rows.extend(ab::rows(other, &bed.scratch, quick)?);
        Ok(rows)
    })
}

/// `flightctl bench --only python`: the Python stage's rows alone.
pub fn run_python(config_dir: &Path, quick: bool, out: Option<&Path>) -> Result<Vec<Row>> {
    measure(config_dir, quick, false, out, python::rows)
}

pub fn run(config_dir: &Path, quick: bool, long: bool, out: Option<&Path>) -> Result<Vec<Row>> {
    measure(config_dir, quick, long, out, |bed| {
        let cfg = StackConfig::load_dir(config_dir)?;
        let mut rows = hop::rows(quick)?;
        rows.extend(harness::rows(&cfg, quick)?);
        rows.extend(lockstep::rows(bed)?);
        rows.extend(realtime::rows(bed)?);
        rows.extend(python::rows(bed)?);
        rows.extend(ops::rows(bed)?);
        Ok(rows)
    })
}
