//! `flightctl run`: starts every stage and the plant in the pipeline's domain, watches them,
//! collects the run through the monitor, writes the run folder and cleans up (also on Ctrl-C).

use crate::monitor;
use crate::trace::Metrics;
use anyhow::{anyhow, bail, Context, Result};
use ipc_types::*;
use quad_config::StackConfig;
use runtime::{Clock, CommonArgs};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};

/// The stages of the stack, in pipeline order.
pub const STACK: [Stage; 5] = [
    Stage::Sensors,
    Stage::Attitude,
    Stage::Heightflow,
    Stage::Controller,
    Stage::Mixer,
];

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
}

#[derive(Debug, Serialize)]
pub struct Summary {
    pub pipeline: String,
    pub clock: String,
    pub seed: u64,
    pub vehicle: String,
    pub noise: bool,
    pub hover_duration_requested_s: f64,
    pub git_revision: String,
    pub layout_version: u64,
    pub started_unix_s: f64,
    pub wall_s: f64,
    /// Of `wall_s`: from the start to the plant's spawn (the monitor, the stages and the
    /// recorder started), and from the plant's end to the last process reaped.
    pub startup_s: f64,
    pub shutdown_s: f64,
    pub sim_s: f64,
    /// Sim seconds per wall second.
    pub speed: f64,
    pub samples_lost: u64,
    pub completed: bool,
    pub metrics: Metrics,
    pub lifecycle_events: usize,
    /// The events of the flight itself, in order: the mixer's failsafe changes and the
    /// commander's own landings (low battery, lost flow), as (stage, event, tick, text).
    pub flight_events: Vec<(String, String, u64, String)>,
    /// Real time only: commands that arrived after their tick, and ticks without a fresh command.
    pub late_commands: Option<u64>,
    pub missed_commands: Option<u64>,
    /// Stage restarts by the supervisor: (stage, tick, reason).
    pub restarts: Vec<(String, u64, String)>,
    /// Hot swaps: stage, hand-over tick, binary, overrides, time from request to hand-over.
    pub swaps: Vec<SwapRecord>,
    /// The recorder's report (messages per topic, samples lost, bytes, CPU), when recording.
    pub recorder: Option<serde_json::Value>,
    /// Lockstep with the stages on one CPU (the recording split): how they hand a tick on.
    pub handover: Option<HandoverReport>,
    pub config: StackConfig,
}

/// The hand-over of a lockstep pipeline whose plant and stages share one CPU
/// ([`runtime::handover`]): what was flown, and how it was chosen.
#[derive(Debug, Clone, Serialize)]
pub struct HandoverReport {
    /// `sleep` (on the doorbells) or `yield` (poll, yielding the CPU, then sleep).
    pub handover: String,
    /// The CPU the stages share.
    pub cpu: usize,
    /// `measured` (by the plant, in the run), `QUAD_HANDOVER` or `QUAD_SPIN_US` (set by the
    /// user), or `not measured` (a run too short for the measurement, or no doorbells: sleep).
    pub source: String,
    /// The plant's last measurement: µs of wall time per tick with each hand-over.
    pub sleep_tick_us: Option<f64>,
    pub yield_tick_us: Option<f64>,
    /// Measurements in the run (one after start-up, then every 50 s of sim).
    pub measurements: usize,
}

impl HandoverReport {
    /// One line for people.
    pub fn text(&self) -> String {
        match (self.sleep_tick_us, self.yield_tick_us) {
            (Some(s), Some(y)) => format!(
                "{} on CPU {} (measured: a tick {s:.1} µs sleeping on the doorbells, {y:.1} µs yielding)",
                self.handover, self.cpu
            ),
            _ => format!("{} on CPU {} ({})", self.handover, self.cpu, self.source),
        }
    }
}

/// The CPU the plant and stages of a lockstep pipeline share with doorbells (`split`, or
/// `QUAD_PIN_STAGES` set by the user), if they share one.
fn shared_stage_cpu(spec: &PipelineSpec, split: Option<(usize, usize)>) -> Option<usize> {
    if spec.clock != Clock::Lockstep || !runtime::bells_enabled() {
        return None;
    }
    let pinned = std::env::var("QUAD_PIN_STAGES")
        .ok()
        .and_then(|v| v.parse::<usize>().ok());
    split.map(|(stages, _)| stages).or(pinned)
}

/// What the run's hand-over was: from the plant's HANDOVER lifecycle events, or
/// `QUAD_HANDOVER`.
fn handover_report(
    cpu: Option<usize>,
    fixed: Option<runtime::handover::Handover>,
    lifecycle: &[StageStatus],
) -> Option<HandoverReport> {
    let cpu = cpu?;
    let measured: Vec<_> = lifecycle
        .iter()
        .filter(|e| e.stage == Stage::Plant as u64 && e.event == lifecycle::HANDOVER)
        .filter_map(|e| runtime::handover::parse_report(&e.text()))
        .collect();
    let report = |h: &str, source: &str, s: Option<f64>, y: Option<f64>| HandoverReport {
        handover: h.to_string(),
        cpu,
        source: source.to_string(),
        sleep_tick_us: s,
        yield_tick_us: y,
        measurements: measured.len(),
    };
    // QUAD_SPIN_US overrides both (every stage polls that long, and the plant measures nothing)
    let spin_set = std::env::var("QUAD_SPIN_US")
        .ok()
        .and_then(|v| v.parse::<u64>().ok());
    Some(match (spin_set, fixed, measured.last()) {
        (Some(us), _, _) => report(
            if us > 0 { "yield" } else { "sleep" },
            "QUAD_SPIN_US",
            None,
            None,
        ),
        (None, Some(h), _) => report(h.name(), runtime::handover::VAR, None, None),
        (None, None, Some((h, s, y))) => report(h.name(), "measured", Some(*s), Some(*y)),
        (None, None, None) => report(
            "sleep",
            "not measured: a short run, or no doorbells",
            None,
            None,
        ),
    })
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

struct Proc {
    name: String,
    program: PathBuf,
    instance: u64,
    /// The stage, program and arguments it was started with (for a restart).
    stage: Option<(Stage, PathBuf, Vec<String>)>,
    restart_requested: bool,
    /// Replaced by a new instance.
    restarted: bool,
    /// A hot-swap shadow of the process at this index, not yet live.
    shadow_for: Option<usize>,
    /// Handed over to a shadow: its clean exit is expected.
    swapped_out: bool,
    /// When the swap that started this shadow was requested.
    swap_requested: Option<Instant>,
    child: Child,
    done: Option<std::process::ExitStatus>,
    /// An observer (recorder) ends by itself after the plant's last sample.
    observer: bool,
    reported: bool,
}

impl Proc {
    fn poll(&mut self) -> Option<std::process::ExitStatus> {
        if self.done.is_none() {
            if let Ok(Some(s)) = self.child.try_wait() {
                self.done = Some(s);
            }
        }
        self.done
    }
    fn terminate(&mut self) {
        if self.poll().is_none() {
            unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        }
    }
    fn kill(&mut self) {
        if self.poll().is_none() {
            let _ = self.child.kill();
        }
        if self.done.is_none() {
            self.done = self.child.wait().ok();
        }
    }
}

fn spawn(
    opts: &PipelineSpec,
    env: &[(&str, String)],
    name: &str,
    program: &Path,
    args: &[String],
    instance: u64,
) -> Result<Proc> {
    let mut cmd = Command::new(program);
    cmd.args(args)
        .env("QUAD_PIPELINE", &opts.pipeline)
        .env(
            "QUAD_CLOCK",
            match opts.clock {
                Clock::Lockstep => "lockstep",
                Clock::Realtime => "realtime",
            },
        )
        .env("QUAD_CONFIG", &opts.config_dir)
        .env("QUAD_INSTANCE", instance.to_string())
        .envs(env.iter().map(|(k, v)| (k, v)));
    if opts.quiet {
        cmd.env(
            "RUST_LOG",
            std::env::var("RUST_LOG").unwrap_or_else(|_| "warn".into()),
        );
    }
    let pin = opts.pin_cpu;
    let parent = std::process::id() as i32;
    {
        use std::os::unix::process::CommandExt;
        // SAFETY: only async-signal-safe libc calls between fork and exec
        unsafe {
            cmd.pre_exec(move || {
                // a stage outlives no supervisor: when this launcher dies (even by kill -9), the
                // stage gets SIGTERM and shuts down cleanly (the launcher spawns from its main
                // thread, which lives as long as the run)
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                if libc::getppid() != parent {
                    libc::raise(libc::SIGTERM);
                }
                if let Some(cpu) = pin {
                    pin_to(cpu);
                }
                Ok(())
            });
        }
    }
    let child = cmd
        .spawn()
        .with_context(|| format!("cannot start {} ({})", name, program.display()))?;
    Ok(Proc {
        name: name.to_string(),
        program: program.to_path_buf(),
        instance,
        stage: None,
        restart_requested: false,
        restarted: false,
        shadow_for: None,
        swapped_out: false,
        swap_requested: None,
        child,
        done: None,
        observer: name == Stage::Recorder.name(),
        reported: false,
    })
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
    let split = default_split(spec);
    // (an unknown QUAD_HANDOVER: an error before anything starts)
    let fixed_handover = runtime::handover::fixed()?;
    let shared_cpu = shared_stage_cpu(spec, split);
    // every process gets the same placement, restarted and swapped-in ones too
    let mut child_env: Vec<(&str, String)> = Vec::new();
    if let Some((stages, observers)) = split {
        child_env.push(("QUAD_PIN_STAGES", stages.to_string()));
        child_env.push(("QUAD_PIN_OBSERVERS", observers.to_string()));
    }
    // `--pin-cpu` pins this thread for the run only: a bench that flies several pipelines from
    // one thread ran every later one on that CPU too (its real-time rows among them)
    let _restore = AffinityGuard::save();
    // real time, `QUAD_RT_CPU_LATENCY_US`: held until the run ends
    let _latency = runtime::CpuLatencyRequest::from_env(spec.clock);
    if let Some(cpu) = spec.pin_cpu {
        pin_to(cpu); // the monitor thread inherits it
    }
    let common = CommonArgs {
        pipeline: spec.pipeline.clone(),
        clock: spec.clock,
        instance: 0,
    };
    let stop = Arc::new(AtomicBool::new(false));
    let latest = Arc::new(std::sync::Mutex::new(monitor::Latest::default()));
    let (ready_tx, ready_rx) = mpsc::channel();
    let truth_out = spec.work_dir.join("truth.bin");
    let mon = {
        let common = common.clone();
        let stop = stop.clone();
        let latest = latest.clone();
        std::thread::spawn(move || {
            if let Some((_, observers)) = split {
                pin_to(observers);
            }
            let r = monitor::run(&common, ready_tx, &stop, &latest, &truth_out);
            if r.as_ref().is_ok_and(|o| !o.ended) && !stop.load(Ordering::SeqCst) {
                runtime::signals::request(); // the monitor's WaitSet saw SIGINT/SIGTERM
            }
            r
        })
    };
    ready_rx
        .recv_timeout(Duration::from_secs(10))
        .map_err(|_| anyhow!("monitor did not start"))?;
    // subscribe to lifecycle events before any stage starts, so no START is missed
    let mut sup = runtime::Runtime::new(Stage::Supervisor, &common)?;
    let life = sup.subscriber::<StageStatus>(64, 0)?;
    let mut procs: Vec<Proc> = Vec::new();
    let mut restarts: Vec<RestartEvent> = Vec::new();
    let mut swaps: Vec<SwapRecord> = Vec::new();
    let mut failed_swaps: Vec<(String, String)> = Vec::new();
    let mut pending_swaps: std::collections::HashMap<u64, SwapArgs> = Default::default();
    let mut shadow_texts: std::collections::HashMap<u64, String> = Default::default();
    let result = (|| -> Result<bool> {
        for (i, (st, program, args)) in spec.stages.iter().enumerate() {
            let mut p = spawn(spec, &child_env, st.name(), program, args, 100 + i as u64)?;
            p.stage = Some((*st, program.clone(), args.clone()));
            procs.push(p);
        }
        wait_started(&life, &mut procs)?;
        plant_spawned = Some(Instant::now());
        procs.push(spawn(
            spec,
            &child_env,
            "plant",
            &spec.bin_dir.join("plant"),
            &spec.plant_args,
            1,
        )?);
        // answer control requests from here on (before, clients are told no supervisor runs)
        let control_server = runtime::control::ControlServer::new(&sup)?;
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
            sup.set_tick(latest.lock().unwrap().truth_tick);
            let mut stop_requested = false;
            let mut restart_requested: Option<Stage> = None;
            let mut swap_requested: Option<(Stage, SwapArgs)> = None;
            control_server.serve(|req| match req.command {
                control::STATUS => ControlResponse::new(
                    true,
                    &status_json(&procs, &latest.lock().unwrap(), &restarts, &swaps),
                ),
                control::SWAP => {
                    let live = |st: Stage| {
                        procs.iter().any(|p| {
                            p.stage.as_ref().is_some_and(|s| s.0 == st)
                                && !p.restarted
                                && p.done.is_none()
                                && p.shadow_for.is_none()
                                && !p.swapped_out
                        })
                    };
                    let busy = procs
                        .iter()
                        .any(|p| p.shadow_for.is_some() && p.done.is_none());
                    match (
                        Stage::ALL.get(req.stage as usize).copied(),
                        serde_json::from_str::<SwapArgs>(&req.text()),
                    ) {
                        (_, Err(e)) => ControlResponse::new(false, &format!("bad swap arguments: {e}")),
                        (Some(st), Ok(_)) if !STACK.contains(&st) => ControlResponse::new(
                            false,
                            &format!("{} cannot be swapped (stages: sensors, attitude, heightflow, controller, mixer)", st.name()),
                        ),
                        (Some(_), Ok(_)) if busy => {
                            ControlResponse::new(false, "another swap is in progress")
                        }
                        (Some(st), Ok(a)) if live(st) => {
                            if let Some(b) = &a.bin {
                                if !Path::new(b).is_file() {
                                    return ControlResponse::new(false, &format!("no binary at {b}"));
                                }
                            }
                            if let Err(e) = StackConfig::load_dir(&spec.config_dir)
                                .and_then(|c| c.with_overrides(&a.sets))
                            {
                                return ControlResponse::new(false, &format!("{e:#}"));
                            }
                            swap_requested = Some((st, a));
                            ControlResponse::new(true, &format!("swapping {}", st.name()))
                        }
                        _ => ControlResponse::new(false, "no such running stage"),
                    }
                }
                control::STOP => {
                    stop_requested = true;
                    ControlResponse::new(true, "stopping")
                }
                control::RESTART => match Stage::ALL.get(req.stage as usize) {
                    Some(st)
                        if procs.iter().any(|p| {
                            p.stage.as_ref().is_some_and(|s| s.0 == *st)
                                && !p.restarted
                                && p.done.is_none()
                        }) =>
                    {
                        restart_requested = Some(*st);
                        ControlResponse::new(true, &format!("restarting {}", st.name()))
                    }
                    _ => ControlResponse::new(false, "no such running stage"),
                },
                _ => ControlResponse::new(false, "unknown command"),
            })?;
            if stop_requested {
                runtime::signals::request();
                return Ok(false);
            }
            if let Some((st, a)) = swap_requested {
                let i = procs
                    .iter()
                    .position(|p| {
                        !p.restarted
                            && p.done.is_none()
                            && p.shadow_for.is_none()
                            && p.stage.as_ref().is_some_and(|s| s.0 == st)
                    })
                    .expect("checked live");
                let (_, program, base_args) = procs[i].stage.clone().unwrap();
                let program = a.bin.as_ref().map(PathBuf::from).unwrap_or(program);
                let mut args = base_args.clone();
                for kv in &a.sets {
                    args.push("--set".into());
                    args.push(kv.clone());
                }
                args.push("--shadow-of".into());
                args.push(procs[i].instance.to_string());
                let instance = 2000 + swaps.len() as u64 + procs.len() as u64;
                let mut p = spawn(spec, &child_env, st.name(), &program, &args, instance)?;
                // what a later restart of the new instance starts with (no --shadow-of)
                args.truncate(args.len() - 2);
                p.stage = Some((st, program.clone(), args));
                p.shadow_for = Some(i);
                p.swap_requested = Some(Instant::now());
                tracing::info!(
                    "supervisor: swapping {} (pid {}) for {} (pid {}), overrides {:?}",
                    st.name(),
                    procs[i].child.id(),
                    program.display(),
                    p.child.id(),
                    a.sets
                );
                pending_swaps.insert(p.instance, a);
                procs.push(p);
            }
            // hand-overs announced on the lifecycle topic (samples of different publishers
            // come in no particular order: readiness first, then hand-overs)
            let mut events = Vec::new();
            while let Some(m) = life.take()? {
                events.push(m);
            }
            events.sort_by_key(|m| m.event != lifecycle::SWAP_READY);
            for m in events {
                let from = m.header.instance_id;
                if m.event == lifecycle::SWAP {
                    let Some(old) = procs.iter().position(|p| p.instance == from) else {
                        continue;
                    };
                    let Some(new) = procs.iter().position(|p| p.shadow_for == Some(old)) else {
                        continue;
                    };
                    procs[old].swapped_out = true;
                    procs[new].shadow_for = None;
                    let st = procs[new].stage.as_ref().unwrap().0;
                    let took = procs[new]
                        .swap_requested
                        .map(|t| t.elapsed())
                        .unwrap_or_default();
                    let a = pending_swaps
                        .remove(&procs[new].instance)
                        .unwrap_or_default();
                    let rec = SwapRecord {
                        stage: st.name().to_string(),
                        tick: m.status as u64,
                        old_pid: procs[old].child.id(),
                        new_pid: procs[new].child.id(),
                        binary: procs[new].program.display().to_string(),
                        binary_hash: binary_hash(&procs[new].program),
                        sets: a.sets.clone(),
                        request_to_handover_ms: took.as_secs_f64() * 1e3,
                        shadow: shadow_texts
                            .remove(&procs[new].instance)
                            .unwrap_or_default(),
                    };
                    sup.lifecycle_of(
                        st,
                        rec.new_pid as u64,
                        lifecycle::SWAP,
                        rec.tick as i64,
                        &format!("tick {} hash {}", rec.tick, &rec.binary_hash[..8]),
                    );
                    tracing::info!(
                        "supervisor: {} swapped at tick {} in {:.1} ms",
                        st.name(),
                        rec.tick,
                        rec.request_to_handover_ms
                    );
                    swaps.push(rec);
                } else if m.event == lifecycle::SWAP_READY {
                    shadow_texts.insert(from, m.text());
                }
            }
            // shadows that died or never got in step: the swap failed, the old one flies on
            for p in procs.iter_mut() {
                if p.shadow_for.is_none() {
                    continue;
                }
                let timed_out = p.swap_requested.is_some_and(|t| t.elapsed() > SWAP_TIMEOUT);
                let exited = p.poll();
                if exited.is_some() || timed_out {
                    p.kill();
                    p.restarted = true;
                    p.shadow_for = None;
                    let why = match exited {
                        Some(s) => format!("shadow exited with {s}"),
                        None => format!("not in step within {SWAP_TIMEOUT:?}"),
                    };
                    let st = p.stage.as_ref().unwrap().0;
                    tracing::warn!("supervisor: swap of {} failed: {why}", st.name());
                    sup.lifecycle_of(st, p.child.id() as u64, lifecycle::SWAP_FAILED, 0, &why);
                    failed_swaps.push((st.name().to_string(), why));
                }
            }
            if let Some(st) = restart_requested {
                for p in procs
                    .iter_mut()
                    .filter(|p| !p.restarted && p.stage.as_ref().is_some_and(|s| s.0 == st))
                {
                    p.restart_requested = true;
                    p.terminate();
                }
            }
            let mut to_restart = Vec::new();
            for (i, p) in procs.iter_mut().enumerate() {
                if p.restarted || p.shadow_for.is_some() {
                    continue;
                }
                if p.swapped_out {
                    if p.poll().is_some() {
                        p.restarted = true; // replaced by its shadow, as planned
                    }
                    continue;
                }
                if let Some(s) = p.poll() {
                    if p.name == "plant" {
                        if !s.success() {
                            bail!("the plant exited with {s}");
                        }
                        // finished only if its END sample came out; else Ctrl-C stopped it
                        let t0 = Instant::now();
                        while !latest.lock().unwrap().ended
                            && t0.elapsed() < Duration::from_millis(500)
                        {
                            std::thread::sleep(Duration::from_millis(5));
                        }
                        return Ok(latest.lock().unwrap().ended);
                    }
                    if p.observer {
                        if !s.success() && !p.reported {
                            // the run goes on; its recording ends here (loss shows in the summary)
                            tracing::warn!("{} exited with {s}; the flight goes on", p.name);
                            p.reported = true;
                        }
                        continue;
                    }
                    if s.success() && !p.restart_requested {
                        // a clean exit without our request: Ctrl-C reached the stage first
                        std::thread::sleep(Duration::from_millis(200));
                        if runtime::signals::terminated() {
                            return Ok(false);
                        }
                    }
                    to_restart.push((i, s));
                }
            }
            for (i, status) in to_restart {
                let (st, program, args) = procs[i].stage.clone().expect("a stage process");
                let now = Instant::now();
                let recent = restarts
                    .iter()
                    .filter(|r| r.stage == st && now.duration_since(r.at) < RESTART_WINDOW)
                    .count();
                sup.lifecycle_of(
                    st,
                    procs[i].child.id() as u64,
                    lifecycle::EXIT,
                    status.code().unwrap_or(-1) as i64,
                    &status.to_string(),
                );
                if recent >= MAX_RESTARTS {
                    bail!("stage {} exited with {status} and was restarted {recent} times in {:?}: giving up", st.name(), RESTART_WINDOW);
                }
                std::thread::sleep(RESTART_BACKOFF * (1 << recent.min(4)) as u32);
                // state lives in outputs: hand the newest outputs to the new instance
                save_resume(&spec.work_dir, st, &latest.lock().unwrap())?;
                let mut args = args.clone();
                args.push("--resume".into());
                args.push(spec.work_dir.display().to_string());
                let instance = 1000 + restarts.len() as u64 + 1;
                let mut p = spawn(spec, &child_env, st.name(), &program, &args, instance)?;
                p.stage = Some((st, program, procs[i].stage.as_ref().unwrap().2.clone()));
                let pid = p.child.id();
                procs[i].restarted = true;
                procs.push(p);
                sup.lifecycle_of(
                    st,
                    pid as u64,
                    lifecycle::RESTART,
                    0,
                    &format!("after {status}"),
                );
                tracing::info!(
                    "supervisor: {} exited ({status}); restarted as pid {pid}",
                    st.name()
                );
                restarts.push(RestartEvent {
                    stage: st,
                    at: now,
                    tick: latest.lock().unwrap().truth_tick,
                    reason: status.to_string(),
                    pid,
                });
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    })();
    let plant_done = Instant::now();
    // give the monitor the last samples, then stop everything
    let deadline = Instant::now() + Duration::from_secs(3);
    while !mon.is_finished() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(1));
    }
    stop.store(true, Ordering::SeqCst);
    for p in procs.iter_mut().filter(|p| !p.observer) {
        p.terminate();
    }
    let deadline = Instant::now() + Duration::from_secs(3);
    for p in procs.iter_mut().filter(|p| !p.observer) {
        while p.poll().is_none() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(1));
        }
        p.kill();
    }
    // observers finish their files: ask them to stop, give them time
    for p in procs.iter_mut().filter(|p| p.observer) {
        if !matches!(result, Ok(true)) {
            p.terminate();
        }
    }
    let deadline = Instant::now() + Duration::from_secs(60);
    for p in procs.iter_mut().filter(|p| p.observer) {
        while p.poll().is_none() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(1));
        }
        if p.poll().is_none() {
            p.terminate();
            std::thread::sleep(Duration::from_secs(2));
        }
        p.kill();
    }
    let mut observed = mon.join().map_err(|_| anyhow!("monitor panicked"))??;
    observed.restarts = restarts
        .iter()
        .map(|r| (r.stage.name().to_string(), r.tick, r.reason.clone()))
        .collect();
    observed.swaps = swaps;
    observed.failed_swaps = failed_swaps;
    observed.startup_s = plant_spawned.map_or(0.0, |t| (t - t_start).as_secs_f64());
    observed.handover = handover_report(shared_cpu, fixed_handover, &observed.lifecycle);
    drop(life);
    drop(sup);
    runtime::sweep_shm(&spec.pipeline);
    observed.shutdown_s = plant_done.elapsed().as_secs_f64();
    Ok((observed, result?))
}

/// The CPUs this process may run on, as it started (before any pinning).
fn allowed_cpus() -> &'static [usize] {
    static CPUS: std::sync::OnceLock<Vec<usize>> = std::sync::OnceLock::new();
    CPUS.get_or_init(runtime::allowed_cpus)
}

/// Default placement of a recording lockstep pipeline: plant and stages on one CPU, monitor and
/// recorder on another (`QUAD_PIN_STAGES` / `QUAD_PIN_OBSERVERS` in the children's environment).
/// The lockstep stages hand each tick on in sequence, so one CPU serves them (they spin-yield to
/// each other) while the recorder, which needs about half a core, works on the other instead of
/// competing with spinning stages: +15–24 % (interleaved runs, session 5; bench rows "stages on
/// CPU 0, observers on CPU 1": +9 % in session 4, +31 % in session 5). Without the recorder the
/// stages are faster spread over both CPUs (−20 % pinned), so only a recording pipeline is
/// split. The pair is chosen by the pipeline's name, so that parallel pipelines (tests) spread
/// over the CPUs. Not used in real time, with `--pin-cpu`, when either variable is already set,
/// with fewer than 2 CPUs, or with `QUAD_PIN=off`.
fn default_split(opts: &PipelineSpec) -> Option<(usize, usize)> {
    let recording = opts.stages.iter().any(|(st, _, _)| *st == Stage::Recorder);
    if opts.clock != Clock::Lockstep || opts.pin_cpu.is_some() || !recording {
        return None;
    }
    let set = |k: &str| std::env::var_os(k).is_some();
    if set("QUAD_PIN_STAGES")
        || set("QUAD_PIN_OBSERVERS")
        || std::env::var("QUAD_PIN").is_ok_and(|v| v == "off")
    {
        return None;
    }
    let cpus = allowed_cpus();
    if cpus.len() < 2 {
        return None;
    }
    // FNV-1a of the name
    let h = opts
        .pipeline
        .bytes()
        .fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
            (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
        });
    let a = (h % cpus.len() as u64) as usize;
    Some((cpus[a], cpus[(a + 1) % cpus.len()]))
}

/// Restores the calling thread's CPU affinity when dropped.
struct AffinityGuard(Option<libc::cpu_set_t>);

impl AffinityGuard {
    fn save() -> AffinityGuard {
        unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            let ok =
                libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) == 0;
            AffinityGuard(ok.then_some(set))
        }
    }
}

impl Drop for AffinityGuard {
    fn drop(&mut self) {
        if let Some(set) = &self.0 {
            unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), set) };
        }
    }
}

/// Pins the calling thread (and what it forks) to one CPU.
pub fn pin_to(cpu: usize) {
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut set);
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
    }
}

/// A `key=N` count from the plant's EXIT lifecycle text (real time: late, missed).
fn plant_count(obs: &monitor::Observed, key: &str) -> Option<u64> {
    let exit = obs
        .lifecycle
        .iter()
        .rev()
        .find(|e| e.stage == Stage::Plant as u64 && e.event == lifecycle::EXIT)?;
    exit.text().split_whitespace().find_map(|kv| {
        kv.strip_prefix(&format!("{key}="))
            .and_then(|v| v.parse().ok())
    })
}

/// Restart policy: at most this many restarts of one stage per window, with doubling backoff.
pub const MAX_RESTARTS: usize = 5;
pub const RESTART_WINDOW: Duration = Duration::from_secs(60);
pub const RESTART_BACKOFF: Duration = Duration::from_millis(20);

struct RestartEvent {
    stage: Stage,
    at: Instant,
    tick: u64,
    reason: String,
    pid: u32,
}

/// Writes the newest outputs a stage resumes from.
fn save_resume(dir: &Path, st: Stage, l: &monitor::Latest) -> Result<()> {
    use runtime::resume::save;
    match st {
        Stage::Sensors => l.imu.iter().try_for_each(|m| save(dir, st, m)),
        Stage::Attitude => l.attitude.iter().try_for_each(|m| save(dir, st, m)),
        Stage::Heightflow => l.height.iter().try_for_each(|m| save(dir, st, m)),
        Stage::Controller => {
            l.controller_resume()
                .iter()
                .try_for_each(|m| save(dir, st, m))?;
            l.height.iter().try_for_each(|m| save(dir, st, m))
        }
        Stage::Mixer => l.motor.iter().try_for_each(|m| save(dir, st, m)),
        _ => Ok(()),
    }
}

/// Arguments of a swap request (JSON in the control request's text).
#[derive(Debug, Clone, Default, Serialize, serde::Deserialize)]
pub struct SwapArgs {
    /// The new binary (default: the one the stage runs).
    pub bin: Option<String>,
    /// Configuration overrides for the new instance (on top of the run's).
    #[serde(default)]
    pub sets: Vec<String>,
}

/// One completed hot swap.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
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

/// A shadow that is not in step by then is stopped; the old instance flies on.
pub const SWAP_TIMEOUT: Duration = Duration::from_secs(20);

/// FNV-1a 64 of a file, hex (identifies the binary a stage runs), cached per path and mtime.
pub fn binary_hash(path: &Path) -> String {
    use std::collections::HashMap;
    use std::sync::Mutex;
    static CACHE: Mutex<Option<HashMap<(PathBuf, std::time::SystemTime), String>>> =
        Mutex::new(None);
    let mtime = std::fs::metadata(path)
        .and_then(|m| m.modified())
        .unwrap_or(std::time::UNIX_EPOCH);
    let key = (path.to_path_buf(), mtime);
    let mut cache = CACHE.lock().unwrap();
    if let Some(h) = cache.get_or_insert_with(HashMap::new).get(&key) {
        return h.clone();
    }
    let h = match std::fs::read(path) {
        Ok(bytes) => {
            let mut h: u64 = 0xcbf29ce484222325;
            for b in bytes {
                h ^= b as u64;
                h = h.wrapping_mul(0x100000001b3);
            }
            format!("{h:016x}")
        }
        Err(_) => "unreadable".repeat(2)[..16].to_string(),
    };
    cache.as_mut().unwrap().insert(key, h.clone());
    h
}

/// `flightctl status --json`: one entry per running process.
fn status_json(
    procs: &[Proc],
    l: &monitor::Latest,
    restarts: &[RestartEvent],
    swaps: &[SwapRecord],
) -> String {
    let mut rows = Vec::new();
    for p in procs
        .iter()
        .filter(|p| !p.restarted && !(p.swapped_out && p.done.is_some()))
    {
        let stage = Stage::from_name(&p.name);
        let beat = stage.and_then(|s| l.status.get(&(s as u64)));
        rows.push(serde_json::json!({
            "stage": p.name,
            "pid": p.child.id(),
            "instance": p.instance,
            "binary": p.program.display().to_string(),
            "last_tick": beat.map(|b| b.header.tick),
            "binary_hash": binary_hash(&p.program),
            "health": match (p.done, p.shadow_for.is_some(), p.swapped_out) {
                (Some(s), _, _) => format!("exited ({s})"),
                (None, true, _) => "shadow".to_string(),
                (None, _, true) => "handing over".to_string(),
                (None, false, false) => "running".to_string(),
            },
            "restarts": restarts.iter().filter(|r| Some(r.stage) == stage).count(),
        }));
    }
    serde_json::json!({ "tick": l.truth_tick, "processes": rows, "swaps": swaps, "restarts": restarts.iter().map(|r| serde_json::json!({"stage": r.stage.name(), "tick": r.tick, "reason": r.reason, "pid": r.pid})).collect::<Vec<_>>() }).to_string()
}

/// Runs one mission in the multi-process pipeline. Returns the run folder and its summary.
pub fn run(opts: &RunOptions) -> Result<(PathBuf, Summary)> {
    // (checked again by fly_pipeline; here before the run folder exists)
    runtime::handover::fixed()?;
    runtime::rt_pin_chain()?;
    let hover = format!("mission.hover_s={}", opts.duration);
    let cfg = StackConfig::load_dir(&opts.config_dir)?
        .with_overrides(&opts.sets)?
        .with_overrides(&[hover.clone()])?;
    for b in ["plant", "quad-stage"] {
        if !opts.bin_dir.join(b).exists() {
            bail!(
                "binary {} not found in {} (run `cargo build --release`)",
                b,
                opts.bin_dir.display()
            );
        }
    }
    let mut set_args = vec![];
    for s in opts.sets.iter().chain(std::iter::once(&hover)) {
        set_args.push("--set".to_string());
        set_args.push(s.clone());
    }
    let stage_bin = opts.bin_dir.join("quad-stage");
    let stages = STACK
        .iter()
        .map(|st| {
            let mut args = vec![st.name().to_string()];
            args.extend(set_args.iter().cloned());
            (*st, stage_bin.clone(), args)
        })
        .collect();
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
    let mut stages: Vec<(Stage, PathBuf, Vec<String>)> = stages;
    if opts.record {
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
        // first, so that it sees as much of the start-up as it can
        stages.insert(0, (Stage::Recorder, rec_bin, args));
    }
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
    let spec = PipelineSpec {
        pipeline: opts.pipeline.clone(),
        clock: opts.clock,
        config_dir: opts.config_dir.clone(),
        bin_dir: opts.bin_dir.clone(),
        stages,
        observers: 1 + opts.record as usize,
        work_dir: dir.clone(),
        pin_cpu: opts.pin_cpu,
        plant_args,
        quiet: opts.quiet,
    };
    let wall0 = Instant::now();
    let (observed, completed) = fly_pipeline(&spec)?;
    let wall = wall0.elapsed().as_secs_f64();

    let recorder: Option<serde_json::Value> = std::fs::read_to_string(dir.join("recorder.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    if opts.record && recorder.is_none() {
        tracing::warn!("the recorder wrote no report");
    }
    let rec_lost = recorder
        .as_ref()
        .and_then(|r| r["lost_total"].as_u64())
        .unwrap_or(0);
    let metrics = observed.metrics.clone();
    let sim_s = metrics.sim_time_s;
    let summary = Summary {
        pipeline: opts.pipeline.clone(),
        clock: format!("{:?}", opts.clock).to_lowercase(),
        seed: opts.seed,
        vehicle: opts.vehicle.clone(),
        noise: opts.noise,
        hover_duration_requested_s: opts.duration,
        git_revision: git_revision(),
        layout_version: LAYOUT_VERSION,
        started_unix_s: started.as_secs_f64(),
        wall_s: wall,
        startup_s: observed.startup_s,
        shutdown_s: observed.shutdown_s,
        sim_s,
        speed: if wall > 0.0 { sim_s / wall } else { 0.0 },
        samples_lost: observed.lost + rec_lost,
        completed,
        metrics,
        lifecycle_events: observed.lifecycle_events,
        flight_events: flight_events(&observed.lifecycle),
        late_commands: plant_count(&observed, "late"),
        missed_commands: plant_count(&observed, "missed"),
        restarts: observed.restarts.clone(),
        swaps: observed.swaps.clone(),
        recorder,
        handover: observed.handover.clone(),
        config: cfg,
    };
    std::fs::write(
        dir.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    if !completed {
        bail!("run interrupted; partial results in {}", dir.display());
    }
    Ok((dir, summary))
}

/// Waits until every process spawned so far (`procs`: the stages and the recorder) announced
/// START on the lifecycle topic. A START counts by its pid: the monitor, in this process,
/// announces one too, and counting distinct stages let it stand in for the last spawned one —
/// the plant then started while the recorder was still opening its topics, and the recorder
/// missed the first ticks of the topics it opened last (session 9: in lockstep with a larger
/// observer window it stalled the run 2 s, at 64 the first ticks were silently not recorded).
fn wait_started(life: &runtime::Input<StageStatus>, procs: &mut [Proc]) -> Result<()> {
    let mut waiting: std::collections::HashSet<u64> =
        procs.iter().map(|p| p.child.id() as u64).collect();
    let deadline = Instant::now() + Duration::from_secs(20);
    while !waiting.is_empty() {
        while let Some(m) = life.take()? {
            if m.event == lifecycle::START {
                waiting.remove(&m.pid);
            }
        }
        for p in procs.iter_mut() {
            if let Some(s) = p.poll() {
                bail!("stage {} exited at start with {s}", p.name);
            }
        }
        if Instant::now() > deadline {
            let late: Vec<&str> = procs
                .iter()
                .filter(|p| waiting.contains(&(p.child.id() as u64)))
                .map(|p| p.name.as_str())
                .collect();
            bail!("stages did not start within 20 s: {}", late.join(", "));
        }
        if runtime::signals::terminated() {
            bail!("interrupted");
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    Ok(())
}

/// The lifecycle events of the flight itself (failsafe, low battery, lost flow).
fn flight_events(lifecycle: &[StageStatus]) -> Vec<(String, String, u64, String)> {
    lifecycle
        .iter()
        .filter(|e| {
            matches!(
                e.event,
                lifecycle::FAILSAFE | lifecycle::LOW_BATTERY | lifecycle::FLOW_LOST
            )
        })
        .map(|e| {
            (
                STAGES.get(e.stage as usize).unwrap_or(&"?").to_string(),
                lifecycle::NAMES
                    .get(e.event as usize)
                    .unwrap_or(&"?")
                    .to_string(),
                e.header.tick,
                e.text(),
            )
        })
        .collect()
}

/// Prints the short human summary.
pub fn print_summary(dir: &Path, s: &Summary) {
    let m = &s.metrics;
    println!("run folder   {}", dir.display());
    println!(
        "mission      {} (hover {:.1} s within {:.2} m of the commanded height, of {:.1} s requested; airborne {:.1} s){}{}",
        match m.end_reason.as_str() {
            "landed" => "landed".to_string(),
            "not_landed" => "did not land".to_string(),
            r => format!("ended: {r}"),
        },
        m.hover_s,
        m.hover_band_m,
        s.hover_duration_requested_s,
        m.airborne_s,
        if m.collision {
            format!(", COLLISION at {:.2} m/s", m.impact_speed)
        } else {
            String::new()
        },
        if m.crash {
            format!(", CRASH at {:.2} m/s", m.impact_speed)
        } else {
            String::new()
        },
    );
    if let Some(f) = &m.failure {
        println!("FAILED       {} at {:.2} s", f.reason, f.time_s);
    }
    for (stage, event, tick, text) in &s.flight_events {
        println!("event        {stage} {event} at tick {tick}: {text}");
    }
    println!(
        "drift        max {:.3} m from start, {:.3} m at end of hover; max tilt {:.1} deg",
        m.max_horizontal_m, m.final_horizontal_m, m.max_tilt_deg
    );
    println!(
        "RMS error    roll {:.2} deg, pitch {:.2} deg, yaw {:.2} deg, height {:.1} mm, vz {:.3} m/s, vxy {:.3} m/s, position {:.3} m",
        m.rms_roll_deg, m.rms_pitch_deg, m.rms_yaw_deg, m.rms_height_m * 1e3, m.rms_vz_m_s, m.rms_vxy_m_s, m.rms_position_m
    );
    println!(
        "speed        {:.1} s sim in {:.1} s wall ({:.0}x real time, {}), {} samples lost",
        s.sim_s, s.wall_s, s.speed, s.clock, s.samples_lost
    );
    if let Some(h) = &s.handover {
        println!("hand-over    {}", h.text());
    }
}
