//! The monitor: an observer of a running pipeline that scores the run as it flies (truth against
//! estimates and setpoints: the summary's metrics), streams the ground truth to truth.bin, keeps
//! the lifecycle events, and acknowledges each tick, so that in lockstep the plant never outruns
//! it (zero loss). Its memory does not grow with the run's length.

use crate::trace::{truth_record, Metrics, Online};
use anyhow::{Context, Result};
use ipc_types::*;
use runtime::{CommonArgs, Next, Runtime};
use std::sync::mpsc;
use std::time::Duration;

/// The newest output of every stage and its last heartbeat: what a restarted stage resumes
/// from, and what `flightctl status` reports.
#[derive(Debug, Default, Clone)]
pub struct Latest {
    pub imu: Option<ImuCal>,
    pub attitude: Option<AttitudeEst>,
    pub height: Option<HeightEst>,
    /// The controller's newest setpoints (its state), newest last.
    pub setpoints: std::collections::VecDeque<Setpoint>,
    /// The tick of the controller's newest thrust/moments, the last output it sends per tick.
    pub thrust_moments_tick: Option<u64>,
    pub motor: Option<MotorPwm>,
    pub truth_tick: u64,
    /// The plant's END sample was seen: the run finished (not interrupted).
    pub ended: bool,
    /// Last lifecycle event per stage index.
    pub status: std::collections::BTreeMap<u64, StageStatus>,
}

impl Latest {
    /// Setpoints kept for [`Latest::controller_resume`].
    pub const SETPOINTS: usize = 32;

    /// The setpoint a restarted controller resumes from: that of the newest tick whose
    /// thrust/moments (the controller's last output of a tick) went out. A controller killed
    /// between its setpoint and its thrust/moments of tick k resumes after k − 1 and sends
    /// k again (a repeat of the setpoint, which consumers drop); resuming after k would leave
    /// the mixer waiting for thrust/moments of k, which nobody sends (a lockstep stall).
    pub fn controller_resume(&self) -> Option<Setpoint> {
        match self.thrust_moments_tick {
            Some(t) => self
                .setpoints
                .iter()
                .rev()
                .find(|s| s.header.tick <= t)
                .or(self.setpoints.front())
                .copied(),
            None => self.setpoints.back().copied(),
        }
    }
}

/// What the monitor saw.
#[derive(Debug, Default)]
pub struct Observed {
    pub metrics: Metrics,
    /// Truth samples (plant ticks) seen.
    pub ticks: u64,
    /// Lifecycle events other than heartbeats (they are only counted).
    pub lifecycle: Vec<StageStatus>,
    pub lifecycle_events: usize,
    /// Samples the monitor did not read, over its topics (sequence gaps: overwritten in its
    /// buffers before it woke); those of the truth topic are missing from truth.bin and the
    /// metrics.
    pub lost: u64,
    /// The plant published its last sample (END).
    pub ended: bool,
    /// Restarts done by the supervisor: (stage, tick, reason).
    pub restarts: Vec<(String, u64, String)>,
    /// Hot swaps done by the supervisor, and the ones that failed: (stage, why).
    pub swaps: Vec<crate::launcher::SwapRecord>,
    pub failed_swaps: Vec<(String, String)>,
    /// Set by the launcher: seconds from its start to the plant's spawn, and from the plant's
    /// end to the last process reaped.
    pub startup_s: f64,
    pub shutdown_s: f64,
    /// Set by the launcher: the hand-over on the stages' shared CPU, when they share one.
    pub handover: Option<crate::launcher::HandoverReport>,
    /// Set by the launcher, in real time: the scheduling each process got.
    pub scheduling: Option<crate::launcher::SchedulingReport>,
}

/// Runs the monitor until the plant's END sample, `stop` is set, or a termination request.
/// Sends `()` on `ready` once every subscriber exists. Writes every truth sample to `truth_out`
/// as it comes (see [`truth_record`]).
pub fn run(
    args: &CommonArgs,
    ready: mpsc::Sender<()>,
    stop: &std::sync::atomic::AtomicBool,
    latest: &std::sync::Mutex<Latest>,
    truth_out: &std::path::Path,
) -> Result<Observed> {
    use std::io::Write;
    let mut truth_file = std::io::BufWriter::new(
        std::fs::File::create(truth_out)
            .with_context(|| format!("cannot create {}", truth_out.display()))?,
    );
    let mut rt = Runtime::new(Stage::Monitor, args)?;
    let buf = runtime::observer_buffer();
    let truth = rt.subscriber::<Truth>(buf, 0)?;
    let att = rt.subscriber::<AttitudeEst>(buf, 0)?;
    let height = rt.subscriber::<HeightEst>(buf, 0)?;
    let sp = rt.subscriber::<Setpoint>(buf, 0)?;
    let cmd = rt.subscriber::<AttitudeCmd>(buf, 0)?;
    let tm = rt.subscriber::<ThrustMoments>(buf, 0)?;
    let motor = rt.subscriber::<MotorPwm>(buf, 0)?;
    let imu = rt.subscriber::<ImuCal>(buf, 0)?;
    let life = rt.subscriber::<StageStatus>(buf, 0)?;
    let mut ack = rt.publisher::<ObserverAck>()?;
    let _ = ready.send(());
    let mut obs = Observed::default();
    let mut score = Online::default();
    let mut last_ack = None;
    let mut last_truth: Option<u64> = None;
    let mut batch = runtime::ObserverBatch::new(args.clock);
    // wake on truth only: every stage output of tick k is published before the truth of k + 1
    rt.run(&[&truth, &life], Duration::from_millis(50), |rt| {
        // stage outputs of a tick are published before the plant's next tick: drain them first.
        // Samples that fail validation (a faulty or poisoned writer) are rejected by the stack:
        // they stay out of the metrics and out of what a restarted stage resumes from.
        let mut l = latest.lock().unwrap();
        while let Some(m) = att.take()? {
            if valid(&m) {
                score.attitude(&m);
                l.attitude = Some(m);
            }
        }
        while let Some(m) = height.take()? {
            if valid(&m) {
                score.height(&m);
                l.height = Some(m);
            }
        }
        while let Some(m) = sp.take()? {
            if valid(&m) {
                score.setpoint(&m);
                l.setpoints.push_back(m);
                if l.setpoints.len() > Latest::SETPOINTS {
                    l.setpoints.pop_front();
                }
            }
        }
        while cmd.take()?.is_some() {} // counted for loss only
        while let Some(m) = tm.take()? {
            l.thrust_moments_tick = Some(m.header.tick);
        }
        while let Some(m) = motor.take()? {
            if valid(&m) {
                score.motor(&m);
                l.motor = Some(m);
            }
        }
        while let Some(m) = imu.take()? {
            if valid(&m) {
                l.imu = Some(m);
            }
        }
        while let Some(m) = life.take()? {
            l.status.insert(m.stage, m);
            keep_event(&mut obs, m);
        }
        while let Some(m) = truth.take()? {
            if m.events & truth_events::END != 0 {
                obs.ended = true;
            }
            // the END sample repeats the last tick when the mission ends by landing
            if score.truth(&m) {
                truth_file.write_all(&truth_record(&m))?;
                last_truth = Some(m.header.tick);
            }
        }
        let mut acked = None;
        if let Some(t) = last_truth {
            if last_ack != Some(t) {
                acked = Some(t);
                ack.publish(ObserverAck {
                    header: Header::at(t),
                    lost: 0,
                })?;
                last_ack = Some(t);
                rt.stepped(t);
            }
            l.truth_tick = t;
            l.ended = obs.ended;
        }
        drop(l);
        if let Some(t) = acked {
            batch.after(t);
        }
        obs.lost = truth.lost()
            + att.lost()
            + height.lost()
            + sp.lost()
            + cmd.lost()
            + tm.lost()
            + motor.lost()
            + imu.lost();
        Ok(
            if obs.ended || stop.load(std::sync::atomic::Ordering::SeqCst) {
                Next::Stop
            } else {
                Next::Continue
            },
        )
    })?;
    // the stage outputs of the last tick may still be in flight: drain until the mixer's
    // command of the last truth tick is in (the chain's last output: every other output of
    // the tick was sent before it), for at most END_GRACE (a stage that is down)
    let mut last_motor = latest.lock().unwrap().motor.map(|m| m.header.tick);
    runtime::drain_until_complete(|| {
        while let Some(m) = att.take()? {
            if valid(&m) {
                score.attitude(&m);
            }
        }
        while let Some(m) = sp.take()? {
            if valid(&m) {
                score.setpoint(&m);
            }
        }
        while let Some(m) = motor.take()? {
            if valid(&m) {
                score.motor(&m);
                last_motor = Some(m.header.tick);
            }
        }
        while let Some(m) = life.take()? {
            keep_event(&mut obs, m);
        }
        Ok(matches!((last_truth, last_motor), (Some(t), Some(m)) if m >= t))
    })?;
    // real time: the plant's EXIT, which carries its late and missed commands, comes after its
    // END sample, once its statistics are written (on the normal scheduler, which a busy machine
    // slows): wait for it too, for at most EXIT_GRACE
    if args.clock == runtime::Clock::Realtime && obs.ended {
        let start = std::time::Instant::now();
        while !plant_exited(&obs.lifecycle) && start.elapsed() < EXIT_GRACE {
            std::thread::sleep(Duration::from_millis(1));
            while let Some(m) = life.take()? {
                keep_event(&mut obs, m);
            }
        }
    }
    // (real time: off SCHED_FIFO before the file is written and the ports close)
    rt.leave_realtime();
    truth_file
        .flush()
        .with_context(|| format!("cannot write {}", truth_out.display()))?;
    obs.ticks = score.ticks();
    obs.metrics = score.finish();
    Ok(obs)
}

/// How long the monitor waits, in real time, for the plant's EXIT after its END sample.
const EXIT_GRACE: Duration = Duration::from_secs(2);

/// Whether the plant's EXIT is among `events`.
fn plant_exited(events: &[StageStatus]) -> bool {
    events
        .iter()
        .any(|e| e.stage == Stage::Plant as u64 && e.event == lifecycle::EXIT)
}

fn valid<T: Message>(m: &T) -> bool {
    m.validate().is_ok()
}

/// Counts a lifecycle event and keeps it unless it is a heartbeat.
fn keep_event(obs: &mut Observed, m: StageStatus) {
    obs.lifecycle_events += 1;
    if m.event != lifecycle::HEARTBEAT {
        obs.lifecycle.push(m);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sp(tick: u64) -> Setpoint {
        Setpoint {
            header: Header::at(tick),
            ..Default::default()
        }
    }

    #[test]
    fn a_controller_resumes_after_its_last_complete_tick() {
        let mut l = Latest::default();
        assert!(l.controller_resume().is_none());
        for k in 1..=5 {
            l.setpoints.push_back(sp(k));
        }
        // no thrust/moments seen yet: the newest setpoint
        assert_eq!(l.controller_resume().unwrap().header.tick, 5);
        // killed between the setpoint and the thrust/moments of tick 5
        l.thrust_moments_tick = Some(4);
        assert_eq!(l.controller_resume().unwrap().header.tick, 4);
        // every output of tick 5 went out
        l.thrust_moments_tick = Some(5);
        assert_eq!(l.controller_resume().unwrap().header.tick, 5);
        // the setpoint of the last complete tick was rejected (poisoned): the one before it
        l.setpoints.retain(|s| s.header.tick != 4);
        l.thrust_moments_tick = Some(4);
        assert_eq!(l.controller_resume().unwrap().header.tick, 3);
    }
}
