//! The restart policy: a stage that exits is started again from the newest outputs of the
//! pipeline (its resume files), after a backoff that doubles with each recent restart, at most
//! [`MAX_RESTARTS`] times per [`RESTART_WINDOW`]. A recorder that fails is started again by the
//! same policy, into the run's next segment (`run.N.mcap`, `run.N.rrd`), and so is the MAVLink
//! bridge; when either gives up, the flight goes on without it.

use super::spawn::{Launch, Proc};
use crate::monitor;
use anyhow::{bail, Result};
use ipc_types::*;
use std::path::Path;
use std::process::ExitStatus;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Restart policy: at most this many restarts of one stage per window, with doubling backoff.
pub const MAX_RESTARTS: usize = 5;
pub const RESTART_WINDOW: Duration = Duration::from_secs(60);
pub const RESTART_BACKOFF: Duration = Duration::from_millis(20);

/// One restart of a stage by the supervisor.
pub(super) struct RestartEvent {
    pub stage: Stage,
    pub at: Instant,
    pub tick: u64,
    pub reason: String,
    pub pid: u32,
}

/// The restarts of a run.
#[derive(Default)]
pub(super) struct Restarts {
    pub events: Vec<RestartEvent>,
}

impl Restarts {
    /// Restarts the stage process `procs[i]`, which exited with `status`, from the newest
    /// outputs in `latest`; fails when the stage was restarted too often.
    pub fn restart(
        &mut self,
        launch: &Launch,
        sup: &mut runtime::Runtime,
        procs: &mut Vec<Proc>,
        i: usize,
        status: ExitStatus,
        latest: &Mutex<monitor::Latest>,
    ) -> Result<()> {
        let spec = launch.spec;
        let (st, program, args) = procs[i].stage.clone().expect("a stage process");
        let now = Instant::now();
        let recent = self
            .events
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
        if recent >= MAX_RESTARTS && matches!(st, Stage::Recorder | Stage::Mavlink) {
            // the flight goes on unrecorded (the summary counts what no segment holds), or
            // without its ground-station link
            tracing::warn!(
                "the {} exited with {status} and was restarted {recent} times in {:?}: the rest of the run goes on without it",
                st.name(),
                RESTART_WINDOW
            );
            procs[i].restarted = true;
            return Ok(());
        }
        if recent >= MAX_RESTARTS {
            bail!(
                "stage {} exited with {status} and was restarted {recent} times in {:?}: giving up",
                st.name(),
                RESTART_WINDOW
            );
        }
        std::thread::sleep(RESTART_BACKOFF * (1 << recent.min(4)) as u32);
        let mut resume_args = args.clone();
        if st == Stage::Recorder {
            let segment = 1 + self.events.iter().filter(|r| r.stage == st).count();
            resume_args = next_segment_args(&args, segment);
        } else if st != Stage::Mavlink {
            // (the MAVLink bridge keeps no state: it starts again as it started)
            // state lives in outputs: hand the newest outputs to the new instance
            // (a copy: the monitor thread must not wait on the files being written)
            let newest = latest.lock().unwrap().clone();
            save_resume(&spec.work_dir, st, &newest)?;
            resume_args.push("--resume".into());
            resume_args.push(spec.work_dir.display().to_string());
        }
        let instance = 1000 + self.events.len() as u64 + 1;
        let mut p = launch.spawn(st.name(), &program, &resume_args, instance)?;
        p.stage = Some((st, program, args));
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
        self.events.push(RestartEvent {
            stage: st,
            at: now,
            tick: latest.lock().unwrap().truth_tick,
            reason: status.to_string(),
            pid,
        });
        Ok(())
    }

    /// (stage, tick, reason) of each restart, for the summary.
    pub fn summary(&self) -> Vec<(String, u64, String)> {
        self.events
            .iter()
            .map(|r| (r.stage.name().to_string(), r.tick, r.reason.clone()))
            .collect()
    }
}

/// A restart requested by a client: terminates the stage's live processes; [`super::spawn::reap`]
/// then finds them exited and the policy starts them again.
pub(super) fn terminate_for_restart(procs: &mut [Proc], st: Stage) {
    for p in procs
        .iter_mut()
        .filter(|p| !p.restarted && p.stage() == Some(st))
    {
        p.restart_requested = true;
        p.terminate();
    }
}

/// The arguments of a restarted recorder: the first one's, writing segment `n`, and streaming
/// to the viewer the first one spawned instead of spawning another (rerun's default port).
fn next_segment_args(args: &[String], n: usize) -> Vec<String> {
    let mut out: Vec<String> = args.to_vec();
    if let Some(i) = out.iter().position(|a| a == "--viewer") {
        if out.get(i + 1).is_some_and(|v| v == "spawn") {
            out[i + 1] = "rerun+http://127.0.0.1:9876/proxy".into();
        }
    }
    out.push("--segment".into());
    out.push(n.to_string());
    out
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
