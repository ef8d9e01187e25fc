//! The monitor: an observer of a running pipeline that collects the topics needed for the run's
//! summary (truth, estimates, setpoints, commands, lifecycle) and acknowledges each tick, so that
//! in lockstep the plant never outruns it (zero loss).

use crate::trace::Trace;
use anyhow::Result;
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
    pub setpoint: Option<Setpoint>,
    pub motor: Option<MotorPwm>,
    pub truth_tick: u64,
    /// The plant's END sample was seen: the run finished (not interrupted).
    pub ended: bool,
    /// Last lifecycle event per stage index.
    pub status: std::collections::BTreeMap<u64, StageStatus>,
}

/// What the monitor saw.
#[derive(Debug, Default)]
pub struct Observed {
    pub trace: Trace,
    pub lifecycle: Vec<StageStatus>,
    /// Samples lost per topic (sequence gaps).
    pub lost: u64,
    /// The plant published its last sample (END).
    pub ended: bool,
    /// Restarts done by the supervisor: (stage, tick, reason).
    pub restarts: Vec<(String, u64, String)>,
    /// Hot swaps done by the supervisor, and the ones that failed: (stage, why).
    pub swaps: Vec<crate::launcher::SwapRecord>,
    pub failed_swaps: Vec<(String, String)>,
}

/// Runs the monitor until the plant's END sample, `stop` is set, or a termination request.
/// Sends `()` on `ready` once every subscriber exists.
pub fn run(
    args: &CommonArgs,
    ready: mpsc::Sender<()>,
    stop: &std::sync::atomic::AtomicBool,
    latest: &std::sync::Mutex<Latest>,
) -> Result<Observed> {
    let mut rt = Runtime::new(Stage::Monitor, args)?;
    let buf = 2 * OBSERVER_WINDOW as usize + 8;
    let truth = rt.subscriber::<Truth>(buf, 0)?;
    let att = rt.subscriber::<AttitudeEst>(buf, 0)?;
    let height = rt.subscriber::<HeightEst>(buf, 0)?;
    let sp = rt.subscriber::<Setpoint>(buf, 0)?;
    let cmd = rt.subscriber::<AttitudeCmd>(buf, 0)?;
    let motor = rt.subscriber::<MotorPwm>(buf, 0)?;
    let imu = rt.subscriber::<ImuCal>(buf, 0)?;
    let life = rt.subscriber::<StageStatus>(buf, 0)?;
    let mut ack = rt.publisher::<ObserverAck>()?;
    let _ = ready.send(());
    let mut obs = Observed::default();
    let mut last_ack = None;
    // wake on truth only: every stage output of tick k is published before the truth of k + 1
    rt.run(&[&truth, &life], Duration::from_millis(50), |rt| {
        // stage outputs of a tick are published before the plant's next tick: drain them first.
        // Samples that fail validation (a faulty or poisoned writer) are rejected by the stack:
        // they stay out of the metrics and out of what a restarted stage resumes from.
        while let Some(m) = att.take()? {
            keep(&mut obs.trace.attitude, m);
        }
        while let Some(m) = height.take()? {
            keep(&mut obs.trace.height, m);
        }
        while let Some(m) = sp.take()? {
            keep(&mut obs.trace.setpoint, m);
        }
        while let Some(m) = cmd.take()? {
            keep(&mut obs.trace.attitude_cmd, m);
        }
        while let Some(m) = motor.take()? {
            keep(&mut obs.trace.motor, m);
        }
        let mut last_imu = None;
        while let Some(m) = imu.take()? {
            if m.validate().is_ok() {
                last_imu = Some(m);
            }
        }
        {
            let mut l = latest.lock().unwrap();
            if last_imu.is_some() {
                l.imu = last_imu;
            }
            l.attitude = obs.trace.attitude.last().copied().or(l.attitude);
            l.height = obs.trace.height.last().copied().or(l.height);
            l.setpoint = obs.trace.setpoint.last().copied().or(l.setpoint);
            l.motor = obs.trace.motor.last().copied().or(l.motor);
        }
        while let Some(m) = life.take()? {
            latest.lock().unwrap().status.insert(m.stage, m);
            obs.lifecycle.push(m);
        }
        while let Some(m) = truth.take()? {
            if m.events & truth_events::END != 0 {
                obs.ended = true;
            }
            // the END sample repeats the last tick when the mission ends by landing
            if obs
                .trace
                .truth
                .last()
                .is_none_or(|t: &Truth| t.header.tick < m.header.tick)
            {
                obs.trace.truth.push(m);
            }
        }
        if let Some(t) = obs.trace.truth.last().map(|t| t.header.tick) {
            if last_ack != Some(t) {
                ack.publish(ObserverAck {
                    header: Header::at(t),
                    lost: 0,
                })?;
                last_ack = Some(t);
                rt.stepped(t);
            }
        }
        if let Some(t) = obs.trace.truth.last() {
            let mut l = latest.lock().unwrap();
            l.truth_tick = t.header.tick;
            l.ended = obs.ended;
        }
        obs.lost = truth.lost()
            + att.lost()
            + height.lost()
            + sp.lost()
            + cmd.lost()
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
    // the stage outputs of the last tick may still be in flight
    std::thread::sleep(Duration::from_millis(20));
    while let Some(m) = att.take()? {
        keep(&mut obs.trace.attitude, m);
    }
    while let Some(m) = sp.take()? {
        keep(&mut obs.trace.setpoint, m);
    }
    while let Some(m) = motor.take()? {
        keep(&mut obs.trace.motor, m);
    }
    while let Some(m) = life.take()? {
        obs.lifecycle.push(m);
    }
    Ok(obs)
}

/// Keeps a valid sample.
fn keep<T: Message>(v: &mut Vec<T>, m: T) {
    if m.validate().is_ok() {
        v.push(m);
    }
}
