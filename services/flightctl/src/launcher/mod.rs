//! `flightctl run`: starts every stage and the plant in the pipeline's domain, watches them,
//! collects the run through the monitor, writes the run folder and cleans up (also on Ctrl-C).
//!
//! [`fly_pipeline`] runs the watch loop; its parts are in the submodules: the processes
//! (`spawn`), their CPUs (`placement`), the control requests (`control`), the hot swap
//! (`swap`), the restart policy (`restart`) and the run's summary (`summary`).

mod commands;
mod control;
mod placement;
pub mod python;
mod restart;
mod scheduling;
mod spawn;
mod summary;
mod swap;

pub use placement::pin_to;
pub use restart::{MAX_RESTARTS, RESTART_BACKOFF, RESTART_WINDOW};
pub use scheduling::{ProcessScheduling, SchedulingReport};
pub use summary::{print_summary, HandoverReport, Summary};
pub use swap::{binary_hash, SwapArgs, SwapRecord, SWAP_TIMEOUT};

use crate::monitor;
use anyhow::{bail, Context, Result};
use ipc_types::*;
use placement::AffinityGuard;
use quad_config::StackConfig;
use runtime::{Clock, CommonArgs};
use spawn::{Launch, MonitorThread, Proc, Reaped};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

#[derive(Debug, Clone)]
pub struct RunOptions {
    pub pipeline: String,
    pub clock: Clock,
    pub seed: u64,
    pub vehicle: String,
    pub noise: bool,
    /// Hover time, s.
    pub duration: f64,
    pub out: PathBuf,
    pub config_dir: PathBuf,
    pub sets: Vec<String>,
    /// Folder of the `plant` and `quad-stage` binaries.
    pub bin_dir: PathBuf,
    pub quiet: bool,
    /// Record MCAP + Rerun with the recorder process.
    pub record: bool,
    /// Stream live to a Rerun viewer at this gRPC URL (or `spawn`).
    pub viewer: Option<String>,
    /// Pin the whole pipeline to one CPU (cross-core wake-ups cost more than sharing a core).
    pub pin_cpu: Option<usize>,
    /// Start the MAVLink bridge with these arguments (`quad-mavlink ...` after `--url`).
    pub mavlink: Option<MavlinkOptions>,
    /// Stages that run a Python file instead of `quad-stage` (`--stage-python STAGE=FILE`).
    pub python_stages: Vec<(Stage, PathBuf)>,
}

/// `run --mavlink URL` and its flags: the bridge process's arguments.
#[derive(Debug, Clone, Default)]
pub struct MavlinkOptions {
    pub url: String,
    pub bind: Option<String>,
    pub accept_any_sender: bool,
    pub signing_key: Option<PathBuf>,
}

/// A pipeline to fly: the stage processes and the plant's arguments.
#[derive(Debug, Clone)]
pub struct PipelineSpec {
    pub pipeline: String,
    pub clock: Clock,
    pub config_dir: PathBuf,
    pub bin_dir: PathBuf,
    /// (stage, program, args) of each process started before the plant (stages, recorder).
    pub stages: Vec<(Stage, PathBuf, Vec<String>)>,
    /// Observers the plant must not outrun (the monitor counts as one).
    pub observers: usize,
    /// Where resume files of restarted stages go (the run folder).
    pub work_dir: PathBuf,
    /// Pin every process of the pipeline (and the launcher) to this CPU.
    pub pin_cpu: Option<usize>,
    pub plant_args: Vec<String>,
    pub quiet: bool,
}

/// Folder of the running executable (where cargo puts all our binaries).
pub fn bin_dir() -> PathBuf {
    std::env::current_exe()
        .ok()
        .and_then(|p| p.parent().map(Path::to_path_buf))
        .unwrap_or_else(|| PathBuf::from("."))
}

pub fn git_revision() -> String {
    Command::new("git")
        .args(["rev-parse", "--short", "HEAD"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_else(|| "unknown".into())
}

/// `YYYYMMDD-HHMMSS` (UTC) of a Unix time.
pub fn stamp(unix: u64) -> String {
    let days = (unix / 86400) as i64;
    let secs = unix % 86400;
    // civil-from-days (H. Hinnant)
    let z = days + 719468;
    let era = z.div_euclid(146097);
    let doe = z - era * 146097;
    let yoe = (doe - doe / 1460 + doe / 36524 - doe / 146096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + (m <= 2) as i64;
    format!(
        "{y:04}{m:02}{d:02}-{:02}{:02}{:02}",
        secs / 3600,
        secs / 60 % 60,
        secs % 60
    )
}

/// Starts the monitor, the stages (waiting for each one's START) and the plant; waits for the
/// plant to end the run; stops everything and sweeps the domain's shared memory. Returns what
/// the monitor saw and whether the run completed (false on Ctrl-C).
pub fn fly_pipeline(spec: &PipelineSpec) -> Result<(monitor::Observed, bool)> {
    runtime::check_pipeline_name(&spec.pipeline)?;
    let t_start = Instant::now();
    let mut plant_spawned: Option<Instant> = None;
    // stale files of a crashed run of the same pipeline
    runtime::prepare_domain(&spec.pipeline)?;
    runtime::signals::install();
    // (before any pinning of this thread)
    let split = placement::default_split(spec);
    // (an unknown QUAD_HANDOVER: an error before anything starts)
    let fixed_handover = runtime::handover::fixed()?;
    let shared_cpu = placement::shared_stage_cpu(spec, split);
    let launch = Launch::new(spec, split);
    // `--pin-cpu` pins this thread for the run only: a bench that flies several pipelines from
    // one thread ran every later one on that CPU too (its real-time rows among them)
    let _restore = AffinityGuard::save();
    // real time, `QUAD_RT_CPU_LATENCY_US`: held until the run ends
    let _latency = runtime::CpuLatencyRequest::from_env(spec.clock);
    // real time: whether the plant, the stages and the monitor may take their priority (one
    // line when not), and what each process gets
    let mut scheduling = scheduling::Scheduling::check(spec.clock);
    if let Some(cpu) = spec.pin_cpu {
        pin_to(cpu); // the monitor thread inherits it
    }
    let common = CommonArgs {
        pipeline: spec.pipeline.clone(),
        clock: spec.clock,
        instance: 0,
    };
    let monitor = MonitorThread::start(&common, split, spec.work_dir.join("truth.bin"))?;
    let latest = monitor.latest.clone();
    // subscribe to lifecycle events before any stage starts, so no START is missed
    let mut sup = runtime::Runtime::new(Stage::Supervisor, &common)?;
    let life = sup.subscriber::<StageStatus>(64, 0)?;
    let mut procs: Vec<Proc> = Vec::new();
    let mut restarts = restart::Restarts::default();
    let mut swaps = swap::Swaps::default();
    let result = (|| -> Result<bool> {
        launch.start_stages(&life, &mut procs)?;
        plant_spawned = Some(Instant::now());
        procs.push(launch.spawn_plant()?);
        // answer control requests from here on (before, clients are told no supervisor runs)
        let control_server = runtime::control::ControlServer::new(&sup)?;
        let cfg = quad_config::StackConfig::load_dir(&spec.config_dir)?;
        let mut commands = commands::Commands::new(&sup, spec.clock, cfg.gains.commander.lead_s)?;
        std::fs::write(
            spec.work_dir.join("supervisor.json"),
            serde_json::json!({"pipeline": spec.pipeline, "pid": std::process::id()}).to_string(),
        )
        .ok();
        // watch: the plant ends the run; a stage that dies is restarted by policy
        loop {
            if runtime::signals::terminated() {
                return Ok(false);
            }
            let (tick, ended) = {
                let l = latest.lock().unwrap();
                (l.truth_tick, l.ended)
            };
            sup.set_tick(tick);
            if let Some(s) = &mut scheduling {
                s.sample(&mut procs, monitor.tid(), tick > 0 && !ended);
            }
            let asked = control::serve(
                &control_server,
                spec,
                &procs,
                &latest,
                &restarts.events,
                &swaps.done,
                &mut commands,
            )?;
            if asked.stop {
                runtime::signals::request();
                return Ok(false);
            }
            if let Some((st, args)) = asked.swap {
                swaps.start_shadow(&launch, &mut procs, st, args)?;
            }
            swaps.take_handovers(&mut sup, &life, &mut procs)?;
            swaps.drop_failed_shadows(&mut sup, &mut procs);
            if let Some(st) = asked.restart {
                restart::terminate_for_restart(&mut procs, st);
            }
            match spawn::reap(&mut procs, &latest)? {
                Reaped::Ended(completed) => return Ok(completed),
                Reaped::Exited(exited) => {
                    for (i, status) in exited {
                        restarts.restart(&launch, &mut sup, &mut procs, i, status, &latest)?;
                    }
                }
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    })();
    let plant_done = Instant::now();
    // give the monitor the last samples, then stop everything
    monitor.stop(Duration::from_secs(3));
    spawn::stop_all(&mut procs, matches!(result, Ok(true)));
    let mut observed = monitor.join()?;
    observed.restarts = restarts.summary();
    observed.swaps = swaps.done;
    observed.failed_swaps = swaps.failed;
    observed.startup_s = plant_spawned.map_or(0.0, |t| (t - t_start).as_secs_f64());
    observed.handover = summary::handover_report(shared_cpu, fixed_handover, &observed.lifecycle);
    observed.scheduling = scheduling.map(scheduling::Scheduling::report);
    drop(life);
    drop(sup);
    runtime::sweep_shm(&spec.pipeline);
    observed.shutdown_s = plant_done.elapsed().as_secs_f64();
    Ok((observed, result?))
}

/// Runs one mission in the multi-process pipeline. Returns the run folder and its summary.
pub fn run(opts: &RunOptions) -> Result<(PathBuf, Summary)> {
    // (checked again by fly_pipeline; here before the run folder exists, so that a run refused
    // for a bad setting leaves no folder)
    runtime::handover::fixed()?;
    runtime::rt_pin_chain()?;
    runtime::settings::check()?;
    let hover = format!("mission.hover_s={}", opts.duration);
    let cfg = StackConfig::load_dir(&opts.config_dir)?
        .with_overrides(&opts.sets)?
        .with_overrides(std::slice::from_ref(&hover))?;
    for b in ["plant", "quad-stage"] {
        if !opts.bin_dir.join(b).exists() {
            bail!(
                "binary {} not found in {} (run `cargo build --release`)",
                b,
                opts.bin_dir.display()
            );
        }
    }
    // the venv's Python, before anything starts
    let interp = match opts.python_stages.is_empty() {
        true => None,
        false => Some(python::interpreter()?),
    };
    let mut stages = stack_processes(opts, &hover);
    for (st, file) in &opts.python_stages {
        if !file.is_file() {
            bail!("--stage-python {}: no file {}", st.name(), file.display());
        }
        let file = std::fs::canonicalize(file)?;
        let p = stages.iter_mut().find(|p| p.0 == *st).ok_or_else(|| {
            anyhow::anyhow!("--stage-python: {} is not a stage of the stack", st.name())
        })?;
        p.1 = interp.clone().expect("resolved above");
        p.2.insert(0, file.display().to_string());
    }
    let started = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    let dir = opts.out.join(format!(
        "run-{}-seed{}",
        stamp(started.as_secs()),
        opts.seed
    ));
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    // the effective configuration (files + overrides): what the stack flies on, and what the
    // recorder stores, so a replay re-runs a stage with exactly it
    std::fs::write(dir.join("vehicle.toml"), toml::to_string(&cfg.vehicle)?)?;
    std::fs::write(dir.join("gains.toml"), toml::to_string(&cfg.gains)?)?;
    if opts.record {
        // first, so that it sees as much of the start-up as it can
        stages.insert(0, recorder_process(opts, &dir)?);
    }
    if let Some(m) = &opts.mavlink {
        stages.push(mavlink_process(opts, m, &dir)?);
    }
    let spec = PipelineSpec {
        pipeline: opts.pipeline.clone(),
        clock: opts.clock,
        config_dir: opts.config_dir.clone(),
        bin_dir: opts.bin_dir.clone(),
        stages,
        observers: 1 + opts.record as usize,
        work_dir: dir.clone(),
        pin_cpu: opts.pin_cpu,
        plant_args: plant_args(opts),
        quiet: opts.quiet,
    };
    let wall0 = Instant::now();
    let (observed, completed) = fly_pipeline(&spec)?;
    let wall = wall0.elapsed().as_secs_f64();

    let summary = Summary::of_run(opts, cfg, &dir, started, wall, &observed, completed);
    summary.write(&dir)?;
    if !completed {
        bail!("run interrupted; partial results in {}", dir.display());
    }
    Ok((dir, summary))
}

/// (stage, program, args) of the stack's five stage processes, each with the run's overrides
/// and `hover` (the mission's hover time).
fn stack_processes(opts: &RunOptions, hover: &str) -> Vec<(Stage, PathBuf, Vec<String>)> {
    let mut set_args = vec![];
    for s in opts.sets.iter().map(String::as_str).chain([hover]) {
        set_args.push("--set".to_string());
        set_args.push(s.to_string());
    }
    let stage_bin = opts.bin_dir.join("quad-stage");
    STACK
        .iter()
        .map(|st| {
            let mut args = vec![st.name().to_string()];
            args.extend(set_args.iter().cloned());
            (st.stage, stage_bin.clone(), args)
        })
        .collect()
}

/// (stage, program, args) of the recorder, writing into the run folder `dir`.
fn recorder_process(opts: &RunOptions, dir: &Path) -> Result<(Stage, PathBuf, Vec<String>)> {
    let rec_bin = opts.bin_dir.join("recorder");
    if !rec_bin.exists() {
        bail!(
            "binary recorder not found in {} (run `cargo build --release`)",
            opts.bin_dir.display()
        );
    }
    let mut args: Vec<String> = vec![
        "record".into(),
        "--out".into(),
        dir.display().to_string(),
        "--config".into(),
        dir.display().to_string(),
    ];
    for (k, v) in [
        ("seed", opts.seed.to_string()),
        ("vehicle", opts.vehicle.clone()),
        ("noise", opts.noise.to_string()),
        ("clock", format!("{:?}", opts.clock).to_lowercase()),
        ("git_revision", git_revision()),
        ("pipeline", opts.pipeline.clone()),
        ("overrides", opts.sets.join(" ")),
    ] {
        args.push("--meta".into());
        args.push(format!("{k}={v}"));
    }
    if let Some(v) = &opts.viewer {
        args.push("--viewer".into());
        args.push(v.clone());
    }
    Ok((Stage::Recorder, rec_bin, args))
}

/// (stage, program, args) of the MAVLink bridge (`quad-mavlink`), reading the run's effective
/// configuration in `dir` and writing its counts there.
fn mavlink_process(
    opts: &RunOptions,
    m: &MavlinkOptions,
    dir: &Path,
) -> Result<(Stage, PathBuf, Vec<String>)> {
    let bin = opts.bin_dir.join("quad-mavlink");
    if !bin.exists() {
        bail!(
            "binary quad-mavlink not found in {} (run `cargo build --release`)",
            opts.bin_dir.display()
        );
    }
    // a bad URL or key: an error before anything flies
    quad_mavlink::link::parse_url(&m.url)?;
    let mut args: Vec<String> = vec![
        "--url".into(),
        m.url.clone(),
        "--config".into(),
        dir.display().to_string(),
        "--out".into(),
        dir.display().to_string(),
    ];
    if let Some(b) = &m.bind {
        args.extend(["--bind".into(), b.clone()]);
    }
    if m.accept_any_sender {
        args.push("--accept-any-sender".into());
    }
    if let Some(k) = &m.signing_key {
        quad_mavlink::link::load_key(k)?;
        let k = std::fs::canonicalize(k)?;
        args.extend(["--signing-key".into(), k.display().to_string()]);
    }
    Ok((Stage::Mavlink, bin, args))
}

/// The plant's arguments: the vehicle, the noise, the observers it waits for, and a tick limit
/// a minute past the mission's hover.
fn plant_args(opts: &RunOptions) -> Vec<String> {
    let max_ticks = ((opts.duration + 60.0) / TICK_S) as u64;
    let mut plant_args = vec![
        "--seed".into(),
        opts.seed.to_string(),
        "--vehicle".into(),
        opts.vehicle.clone(),
        "--max-ticks".into(),
        max_ticks.to_string(),
        "--observers".into(),
        (1 + opts.record as usize).to_string(),
    ];
    if !opts.noise {
        plant_args.push("--no-noise".into());
    }
    plant_args
}
