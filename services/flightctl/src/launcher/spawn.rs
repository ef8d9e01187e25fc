//! The pipeline's processes: starting them (with the pipeline's environment and placement),
//! the monitor thread, waiting for their START, reaping the ones that exit, and stopping all of
//! them at the end of a run.

use super::placement::pin_to;
use super::PipelineSpec;
use crate::monitor;
use anyhow::{anyhow, bail, Context, Result};
use ipc_types::*;
use runtime::{Clock, CommonArgs};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// One process of the pipeline: a stage, the recorder or the plant.
pub(super) struct Proc {
    pub name: String,
    pub program: PathBuf,
    pub instance: u64,
    /// The stage, program and arguments it was started with (for a restart).
    pub stage: Option<(Stage, PathBuf, Vec<String>)>,
    pub restart_requested: bool,
    /// Replaced by a new instance.
    pub restarted: bool,
    /// A hot-swap shadow of the process at this index, not yet live.
    pub shadow_for: Option<usize>,
    /// Handed over to a shadow: its clean exit is expected.
    pub swapped_out: bool,
    /// When the swap that started this shadow was requested.
    pub swap_requested: Option<Instant>,
    pub child: Child,
    pub done: Option<ExitStatus>,
    /// An observer (recorder) ends by itself after the plant's last sample.
    pub observer: bool,
    pub reported: bool,
}

impl Proc {
    pub fn poll(&mut self) -> Option<ExitStatus> {
        if self.done.is_none() {
            if let Ok(Some(s)) = self.child.try_wait() {
                self.done = Some(s);
            }
        }
        self.done
    }
    pub fn terminate(&mut self) {
        if self.poll().is_none() {
            unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        }
    }
    pub fn kill(&mut self) {
        if self.poll().is_none() {
            let _ = self.child.kill();
        }
        if self.done.is_none() {
            self.done = self.child.wait().ok();
        }
    }
    /// The stage it runs, if it runs one.
    pub fn stage(&self) -> Option<Stage> {
        self.stage.as_ref().map(|s| s.0)
    }
}

/// Starts the processes of one pipeline, each with the same environment.
pub(super) struct Launch<'a> {
    pub spec: &'a PipelineSpec,
    /// Every process gets the same placement, restarted and swapped-in ones too.
    env: Vec<(&'static str, String)>,
}

impl<'a> Launch<'a> {
    /// `split`: the CPUs of the stages and of the observers ([`super::placement::default_split`]).
    pub fn new(spec: &'a PipelineSpec, split: Option<(usize, usize)>) -> Launch<'a> {
        let mut env = Vec::new();
        if let Some((stages, observers)) = split {
            env.push(("QUAD_PIN_STAGES", stages.to_string()));
            env.push(("QUAD_PIN_OBSERVERS", observers.to_string()));
        }
        Launch { spec, env }
    }

    /// Starts `program` with `args` as process `name`, instance `instance` of the pipeline.
    pub fn spawn(
        &self,
        name: &str,
        program: &Path,
        args: &[String],
        instance: u64,
    ) -> Result<Proc> {
        let opts = self.spec;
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
            .env(
                runtime::settings::LAYOUT_VERSION.name,
                ipc_types::LAYOUT_VERSION.to_string(),
            )
            .envs(self.env.iter().map(|(k, v)| (k, v)));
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

    /// Starts the spec's stages (and recorder), and waits for each one's START.
    pub fn start_stages(
        &self,
        life: &runtime::Input<StageStatus>,
        procs: &mut Vec<Proc>,
    ) -> Result<()> {
        for (i, (st, program, args)) in self.spec.stages.iter().enumerate() {
            let mut p = self.spawn(st.name(), program, args, 100 + i as u64)?;
            p.stage = Some((*st, program.clone(), args.clone()));
            procs.push(p);
        }
        wait_started(life, procs)
    }

    /// Starts the plant, which runs the flight.
    pub fn spawn_plant(&self) -> Result<Proc> {
        self.spawn(
            "plant",
            &self.spec.bin_dir.join("plant"),
            &self.spec.plant_args,
            1,
        )
    }
}

/// The monitor, on a thread of this process.
pub(super) struct MonitorThread {
    stop: Arc<AtomicBool>,
    /// Its thread id, once it runs (0 before).
    tid: Arc<std::sync::atomic::AtomicI32>,
    pub latest: Arc<Mutex<monitor::Latest>>,
    handle: JoinHandle<Result<monitor::Observed>>,
}

impl MonitorThread {
    /// Starts the monitor (on the observers' CPU of `split`, if any) and waits until it
    /// subscribed.
    pub fn start(
        common: &CommonArgs,
        split: Option<(usize, usize)>,
        truth_out: PathBuf,
    ) -> Result<MonitorThread> {
        let stop = Arc::new(AtomicBool::new(false));
        let latest = Arc::new(Mutex::new(monitor::Latest::default()));
        let (ready_tx, ready_rx) = mpsc::channel();
        let tid = Arc::new(std::sync::atomic::AtomicI32::new(0));
        let handle = {
            let common = common.clone();
            let stop = stop.clone();
            let latest = latest.clone();
            let tid = tid.clone();
            std::thread::spawn(move || {
                tid.store(runtime::thread_id(), Ordering::SeqCst);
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
        Ok(MonitorThread {
            stop,
            tid,
            latest,
            handle,
        })
    }

    /// The monitor thread's id (0 before it runs).
    pub fn tid(&self) -> i32 {
        self.tid.load(Ordering::SeqCst)
    }

    /// Gives the monitor the last samples (at most `wait`), then tells it to stop.
    pub fn stop(&self, wait: Duration) {
        let deadline = Instant::now() + wait;
        while !self.handle.is_finished() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(1));
        }
        self.stop.store(true, Ordering::SeqCst);
    }

    /// What the monitor saw.
    pub fn join(self) -> Result<monitor::Observed> {
        self.handle
            .join()
            .map_err(|_| anyhow!("monitor panicked"))?
    }
}

/// Waits until every process spawned so far (`procs`: the stages and the recorder) announced
/// START on the lifecycle topic. A START counts by its pid: the monitor, in this process,
/// announces one too, and counting distinct stages let it stand in for the last spawned one —
/// the plant then started while the recorder was still opening its topics, and the recorder
/// missed the first ticks of the topics it opened last (in lockstep, with a large observer
/// window the run stalled 2 s; with a small one the first ticks were silently not recorded).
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

/// What [`reap`] found.
pub(super) enum Reaped {
    /// The run is over: the plant ended it (true) or Ctrl-C did (false).
    Ended(bool),
    /// Stage processes that exited, to restart: (index in the processes, exit status).
    Exited(Vec<(usize, ExitStatus)>),
}

/// Polls the processes that fly (neither replaced nor shadows): the plant's exit ends the run;
/// a stage's or the recorder's failure is for the restart policy (the flight goes on, and a
/// restarted recorder writes the run's next segment).
pub(super) fn reap(procs: &mut [Proc], latest: &Mutex<monitor::Latest>) -> Result<Reaped> {
    let mut exited = Vec::new();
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
        let Some(s) = p.poll() else {
            continue;
        };
        if p.name == "plant" {
            if !s.success() {
                bail!("the plant exited with {s}");
            }
            // finished only if its END sample came out; else Ctrl-C stopped it
            let t0 = Instant::now();
            while !latest.lock().unwrap().ended && t0.elapsed() < Duration::from_millis(500) {
                std::thread::sleep(Duration::from_millis(5));
            }
            return Ok(Reaped::Ended(latest.lock().unwrap().ended));
        }
        if p.observer {
            // a recorder that failed, or was asked to restart (`flightctl restart recorder`
            // closes its segment), records on into the next segment
            if (!s.success() || p.restart_requested) && !p.reported {
                p.reported = true;
                if p.stage() == Some(Stage::Recorder) {
                    if !p.restart_requested {
                        tracing::warn!("{} exited with {s}; the flight goes on", p.name);
                    }
                    exited.push((i, s));
                }
            }
            continue;
        }
        if s.success() && !p.restart_requested {
            // a clean exit without our request: Ctrl-C reached the stage first
            std::thread::sleep(Duration::from_millis(200));
            if runtime::signals::terminated() {
                return Ok(Reaped::Ended(false));
            }
        }
        exited.push((i, s));
    }
    Ok(Reaped::Exited(exited))
}

/// Stops every process: the stages and the plant (SIGTERM, SIGKILL after 3 s), then the
/// observers, which finish their files first (asked to stop unless the run `completed`, when
/// they end by themselves; up to 60 s).
pub(super) fn stop_all(procs: &mut [Proc], completed: bool) {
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
        if !completed {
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
}
