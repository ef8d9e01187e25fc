//! The bridge's slow requests, on a thread of their own so that telemetry never waits for
//! them: a command goes to the supervisor and waits for the commander's answer; a parameter set
//! waits for the hot swap of each stage that owns it; the setpoint stream is flown as its
//! newest target (a changed go-to, a velocity renewed while the stream lasts) and ends in a
//! hold once it stops. At most [`QUEUE`] requests wait; more are refused at once, so a flood
//! costs the pipeline nothing but the refusals.

use super::commands::Target;
use super::link::Peer;
use super::mission::Flying;
use anyhow::Result;
use crossbeam_channel::{bounded, Receiver, Sender, TrySendError};
use ipc_types::{CommandAck, Stage};
use quad_client::command::{self, CommandText};
use quad_client::swap::SwapArgs;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Requests that may wait for the worker.
pub const QUEUE: usize = 8;

/// What the bridge does once the commander takes a command.
#[derive(Debug, Clone)]
pub enum After {
    /// It replaced whatever the ground station flew: no mission, no setpoint stream followed.
    Replace,
    /// It starts this mission.
    Mission(Box<Flying>),
    /// It is part of the mission flown (its landing).
    Keep,
}

impl After {
    /// Whether `text`, once taken, replaces what the ground station flew (a mission started
    /// does too; arming and disarming replace nothing).
    pub fn replaces(&self, text: &CommandText) -> bool {
        match self {
            After::Replace => text.kind != "arm" && text.kind != "disarm",
            After::Mission(_) => true,
            After::Keep => false,
        }
    }
}

pub enum Request {
    /// A ground station's command (`cmd`: its MAV_CMD number, for the answer).
    Command {
        cmd: ::mavlink::dialects::common::MavCmd,
        text: CommandText,
        after: After,
        to: Peer,
    },
    /// A PARAM_SET of parameter `index`: the override, on every owner.
    Param {
        index: usize,
        value: f64,
        set: String,
        owners: &'static [Stage],
        to: Peer,
    },
}

pub enum Answer {
    Command {
        cmd: ::mavlink::dialects::common::MavCmd,
        text: CommandText,
        after: After,
        /// The commander's verdict, or why there was none.
        verdict: Result<CommandAck, String>,
        to: Peer,
    },
    Param {
        index: usize,
        value: f64,
        /// The swaps done, or why the value was not taken.
        result: Result<Vec<String>, String>,
        to: Peer,
    },
    /// Something for the ground station's log: a refused target, a stream that stopped.
    Note(String),
}

/// The newest setpoint of the stream.
#[derive(Default)]
struct Stream {
    target: Option<Target>,
    received: Option<Instant>,
}

pub struct Worker {
    tx: Sender<Request>,
    pub answers: Receiver<Answer>,
    stream: Arc<Mutex<Stream>>,
    pub refused_busy: u64,
}

impl Worker {
    /// Starts the thread for `pipeline`; a setpoint stream silent for `timeout` ends in a hold.
    pub fn start(pipeline: &str, timeout: Duration) -> Worker {
        let (tx, rx) = bounded(QUEUE);
        let (atx, arx) = bounded(1024);
        let stream = Arc::new(Mutex::new(Stream::default()));
        let pipeline = pipeline.to_string();
        let s = stream.clone();
        std::thread::Builder::new()
            .name("mavlink-requests".into())
            .spawn(move || serve(&pipeline, rx, atx, s, timeout))
            .expect("a thread");
        Worker {
            tx,
            answers: arx,
            stream,
            refused_busy: 0,
        }
    }

    /// Queues `r`; gives it back when the queue is full.
    pub fn submit(&mut self, r: Request) -> Result<(), Request> {
        match self.tx.try_send(r) {
            Ok(()) => Ok(()),
            Err(TrySendError::Full(r) | TrySendError::Disconnected(r)) => {
                self.refused_busy += 1;
                Err(r)
            }
        }
    }

    /// How long ago the setpoint stream's newest target came (`None`: none since the last
    /// hold it ended in).
    pub fn stream_age(&self) -> Option<Duration> {
        let s = self.stream.lock().unwrap();
        s.target.as_ref()?;
        s.received.map(|r| r.elapsed())
    }

    /// A new setpoint of the stream.
    pub fn target(&self, t: Target) {
        let mut s = self.stream.lock().unwrap();
        s.target = Some(t);
        s.received = Some(Instant::now());
    }
}

fn serve(
    pipeline: &str,
    rx: Receiver<Request>,
    answers: Sender<Answer>,
    stream: Arc<Mutex<Stream>>,
    timeout: Duration,
) {
    let wait = Duration::from_secs(5);
    let mut acks: Option<runtime::peek::Peek<CommandAck>> = None;
    // the stream's target last sent, when, and whether the commander took it
    let mut flown: Option<(Target, Instant, bool)> = None;
    let send = |acks: &mut Option<runtime::peek::Peek<CommandAck>>,
                text: &CommandText|
     -> Result<CommandAck, String> {
        if acks.is_none() {
            *acks =
                runtime::peek::Peek::<CommandAck>::open(pipeline).map_err(|e| format!("{e:#}"))?;
        }
        let Some(a) = acks.as_ref() else {
            return Err("the pipeline has no commander".into());
        };
        command::send_with(a, pipeline, text, wait).map_err(|e| format!("{e:#}"))
    };
    loop {
        match rx.recv_timeout(Duration::from_millis(10)) {
            Ok(Request::Command {
                cmd,
                text,
                after,
                to,
            }) => {
                let verdict = send(&mut acks, &text);
                if ends_stream(&after, &text, &verdict) {
                    // the ground station chose another mode: the stream it flew is over, and
                    // its silence from now on is no reason to hold
                    stream.lock().unwrap().target = None;
                    flown = None;
                }
                let answer = Answer::Command {
                    cmd,
                    text,
                    after,
                    verdict,
                    to,
                };
                if answers.send(answer).is_err() {
                    return;
                }
            }
            Ok(Request::Param {
                index,
                value,
                set,
                owners,
                to,
            }) => {
                let mut done = Vec::new();
                let mut result = Ok(());
                for st in owners {
                    let args = SwapArgs {
                        sets: vec![set.clone()],
                        ..Default::default()
                    };
                    match quad_client::swap::swap(pipeline, *st, &args, Duration::from_secs(30)) {
                        Ok(rec) => done.push(format!("{} at tick {}", rec.stage, rec.tick)),
                        Err(e) => {
                            result = Err(format!("{}: {e:#}", st.name()));
                            break;
                        }
                    }
                }
                let result = result.map(|_| done);
                if answers
                    .send(Answer::Param {
                        index,
                        value,
                        result,
                        to,
                    })
                    .is_err()
                {
                    return;
                }
            }
            Err(crossbeam_channel::RecvTimeoutError::Timeout) => {}
            Err(crossbeam_channel::RecvTimeoutError::Disconnected) => return,
        }
        // the setpoint stream
        let (target, received) = {
            let s = stream.lock().unwrap();
            (s.target.clone(), s.received)
        };
        let (Some(target), Some(received)) = (target, received) else {
            continue;
        };
        if received.elapsed() > timeout {
            if let Some((_, _, accepted)) = flown.take() {
                stream.lock().unwrap().target = None;
                if !accepted {
                    continue;
                }
                let note = match send(&mut acks, &CommandText::of("hold")) {
                    Ok(_) => format!(
                        "setpoints stopped for {:.1} s: holding",
                        timeout.as_secs_f64()
                    ),
                    Err(e) => format!("setpoints stopped; hold failed: {e}"),
                };
                let _ = answers.send(Answer::Note(note));
            }
            continue;
        }
        let renew = matches!(target, Target::Velocity { .. })
            && flown
                .as_ref()
                .is_some_and(|(_, at, _)| at.elapsed() > timeout / 2);
        if flown.as_ref().is_some_and(|(t, _, _)| t.same_as(&target)) && !renew {
            continue;
        }
        match send(&mut acks, &target.command(timeout.as_secs_f64())) {
            Ok(a) if a.accepted != 0 => flown = Some((target, Instant::now(), true)),
            Ok(a) => {
                // not flown: the same target is not tried again until it changes
                flown = Some((target, Instant::now(), false));
                let _ = answers.send(Answer::Note(format!("target {}", a.text())));
            }
            Err(e) => {
                let _ = answers.send(Answer::Note(format!("target not sent: {e}")));
            }
        }
    }
}

/// Whether a command's verdict ends the setpoint stream: a mode or manoeuvre the commander took
/// in place of it.
fn ends_stream(after: &After, text: &CommandText, verdict: &Result<CommandAck, String>) -> bool {
    matches!(verdict, Ok(a) if a.accepted != 0) && after.replaces(text)
}
