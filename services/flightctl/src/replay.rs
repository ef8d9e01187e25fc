//! Replay of recorded runs: re-publish an MCAP over iceoryx2, or re-run one stage on its recorded
//! inputs and compare its outputs with the recorded ones field by field.

use anyhow::{anyhow, bail, Result};
use ipc_types::*;
use quad_config::StackConfig;
pub use recording::topic;
use recording::{decode, read_run, Recorded};
use runtime::{CommonArgs, Output, Runtime};
use std::collections::HashMap;
use std::path::Path;

/// The stack configuration stored in the recording's metadata.
pub fn recorded_config(
    meta: &[(String, std::collections::BTreeMap<String, String>)],
) -> Result<StackConfig> {
    let cfg = meta
        .iter()
        .find(|(n, _)| n == "config")
        .ok_or_else(|| anyhow!("the recording has no `config` metadata"))?;
    let v = cfg
        .1
        .get("vehicle.toml")
        .ok_or_else(|| anyhow!("no vehicle.toml in the recording"))?;
    let g = cfg
        .1
        .get("gains.toml")
        .ok_or_else(|| anyhow!("no gains.toml in the recording"))?;
    let c = StackConfig {
        vehicle: quad_config::parse_toml(v, "recorded vehicle.toml")?,
        gains: quad_config::parse_toml(g, "recorded gains.toml")?,
    };
    c.check()?;
    Ok(c)
}

/// The first difference between a re-computed and a recorded message.
#[derive(Debug, Clone, PartialEq)]
pub struct Divergence {
    pub topic: &'static str,
    pub tick: u64,
    pub field: String,
    pub recorded: f64,
    pub replayed: f64,
}

impl std::fmt::Display for Divergence {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} diverges at tick {} ({:.3} s): field `{}` recorded {} replayed {}",
            self.topic,
            self.tick,
            self.tick as f64 * TICK_S,
            self.field,
            self.recorded,
            self.replayed
        )
    }
}

/// Compares two messages word by word, ignoring the transport fields of the header.
pub fn first_difference<T: Message>(recorded: &T, replayed: &T) -> Option<Divergence> {
    let a = recording::as_bytes(recorded);
    let b = recording::as_bytes(replayed);
    let fields = (T::TOPIC.flat_fields)();
    for (name, kind, i) in fields {
        if name == "header.instance_id" || name == "header.seq" {
            continue;
        }
        let wa = u64::from_le_bytes(a[i * 8..i * 8 + 8].try_into().unwrap());
        let wb = u64::from_le_bytes(b[i * 8..i * 8 + 8].try_into().unwrap());
        if wa != wb {
            let val = |w: u64| match kind {
                schema::FieldKind::U64 => w as f64,
                schema::FieldKind::I64 => w as i64 as f64,
                _ => f64::from_bits(w),
            };
            return Some(Divergence {
                topic: T::TOPIC.name,
                tick: recorded.header().tick,
                field: name,
                recorded: val(wa),
                replayed: val(wb),
            });
        }
    }
    None
}

/// Result of re-running a stage.
#[derive(Debug)]
pub struct StageReplay {
    pub stage: Stage,
    pub compared: usize,
    pub divergence: Option<Divergence>,
}

fn compare<T: Message>(recorded: &[T], replayed: &[T]) -> (usize, Option<Divergence>) {
    let by_tick: HashMap<u64, &T> = recorded.iter().map(|m| (m.header().tick, m)).collect();
    let mut n = 0;
    for r in replayed {
        if let Some(rec) = by_tick.get(&r.header().tick) {
            n += 1;
            if let Some(d) = first_difference(*rec, r) {
                return (n, Some(d));
            }
        }
    }
    (n, None)
}

/// The ticks of a segment a stage's replay steps on: after the output it resumed from, and,
/// in a run of several segments, up to the last tick every periodic topic of the segment
/// reaches ([`last_complete_tick`]).
#[derive(Debug, Clone, Copy)]
struct Span {
    after: Option<u64>,
    until: Option<u64>,
}

impl Span {
    fn has(&self, tick: u64) -> bool {
        self.after.is_none_or(|a| tick > a) && self.until.is_none_or(|u| tick <= u)
    }
}

/// A stage's replay over a run's segments: the stage `new` for the first segment, and for each
/// later one (the recording has a gap before it) `resume`d from that segment's first recorded
/// output — state lives in outputs — with its tick; `run` steps it on a segment's inputs of
/// its [`Span`]. Returns what it computed, every segment's in order.
fn over_segments<S, O>(
    segs: &[&[Recorded]],
    new: impl Fn() -> S,
    resume: impl Fn(&[Recorded]) -> Result<Option<(S, u64)>>,
    run: impl Fn(&mut S, &[Recorded], Span) -> Result<Vec<O>>,
) -> Result<Vec<O>> {
    let mut out = Vec::new();
    for (i, m) in segs.iter().enumerate() {
        let (mut s, after) = if i == 0 {
            (new(), None)
        } else {
            match resume(m)? {
                Some((s, tick)) => (s, Some(tick)),
                None => continue, // no output of the stage in this segment
            }
        };
        let until = if segs.len() > 1 {
            last_complete_tick(m)?
        } else {
            None
        };
        out.extend(run(&mut s, m, Span { after, until })?);
    }
    Ok(out)
}

/// The last tick of a segment that every periodic topic of the stack reaches: a recorder
/// killed mid-write loses what it still held of each topic, and a topic it drained less
/// recently ends earlier than the others.
fn last_complete_tick(m: &[Recorded]) -> Result<Option<u64>> {
    fn last<T: Message>(m: &[Recorded]) -> Result<Option<u64>> {
        Ok(topic::<T>(m)?.iter().map(|t| t.header().tick).max())
    }
    let lasts = [
        last::<Truth>(m)?,
        last::<RawImu>(m)?,
        last::<ImuCal>(m)?,
        last::<AttitudeEst>(m)?,
        last::<HeightEst>(m)?,
        last::<Battery>(m)?,
        last::<Setpoint>(m)?,
        last::<ThrustMoments>(m)?,
        last::<MotorPwm>(m)?,
    ];
    Ok(lasts.into_iter().flatten().min())
}

/// The first recorded `T` of a segment.
fn first<T: Message>(m: &[Recorded]) -> Result<Option<T>> {
    match m.iter().find(|r| r.topic == T::TOPIC.name) {
        Some(r) => decode::<T>(&r.data).map(Some),
        None => Ok(None),
    }
}

/// Re-runs `stage` on its recorded inputs with `cfg` and compares with its recorded outputs.
/// `path` is a recording or a run's segments ([`recording::read_run`]): over a gap between
/// segments the stage resumes from its first output after the gap, as a restarted stage does.
pub fn replay_stage(path: &Path, stage: Stage, sets: &[String]) -> Result<StageReplay> {
    let read = read_run(path)?;
    if let Some(e) = &read.error {
        if read.segment_starts.len() < 2 {
            bail!("{e}");
        }
        // a recorder killed mid-write leaves its segment's last chunk unfinished
        eprintln!("flightctl: warning: {e}; replaying what was readable");
    }
    let cfg = recorded_config(&read.metadata)?.with_overrides(sets)?;
    let m = &read.messages;
    let mut bounds = read.segment_starts.clone();
    bounds.push(m.len());
    let segs: Vec<&[Recorded]> = bounds.windows(2).map(|w| &m[w[0]..w[1]]).collect();
    let by_tick = |v: Vec<Battery>| -> HashMap<u64, Battery> {
        v.into_iter().map(|r| (r.header.tick, r)).collect()
    };
    let (compared, divergence) = match stage {
        Stage::Sensors => {
            let out = over_segments(
                &segs,
                || sensors::Frontend::new(&cfg),
                |m| {
                    Ok(first::<ImuCal>(m)?
                        .map(|o| (sensors::Frontend::resume(&cfg, &o), o.header.tick)))
                },
                |s, m, a| {
                    Ok(topic::<RawImu>(m)?
                        .iter()
                        .filter(|x| a.has(x.header.tick))
                        .map(|x| s.step(x))
                        .collect())
                },
            )?;
            compare(&topic::<ImuCal>(m)?, &out)
        }
        Stage::Attitude => {
            let out = over_segments(
                &segs,
                || attitude::Estimator::new(&cfg),
                |m| {
                    Ok(first::<AttitudeEst>(m)?
                        .map(|o| (attitude::Estimator::resume(&cfg, &o), o.header.tick)))
                },
                |s, m, a| {
                    Ok(topic::<ImuCal>(m)?
                        .iter()
                        .filter(|x| a.has(x.header.tick))
                        .map(|x| s.step(x))
                        .collect())
                },
            )?;
            compare(&topic::<AttitudeEst>(m)?, &out)
        }
        Stage::Heightflow => {
            let out = over_segments(
                &segs,
                || heightflow::Estimator::new(&cfg),
                |m| {
                    Ok(first::<HeightEst>(m)?
                        .map(|o| (heightflow::Estimator::resume(&cfg, &o), o.header.tick)))
                },
                |s, m, a| {
                    let range: HashMap<u64, Range> = topic::<Range>(m)?
                        .into_iter()
                        .map(|r| (r.header.tick, r))
                        .collect();
                    let flow: HashMap<u64, Flow> = topic::<Flow>(m)?
                        .into_iter()
                        .map(|r| (r.header.tick, r))
                        .collect();
                    Ok(topic::<AttitudeEst>(m)?
                        .iter()
                        .filter(|x| a.has(x.header.tick))
                        .filter_map(|x| {
                            let k = x.header.tick;
                            s.step(x, range.get(&k), flow.get(&k))
                        })
                        .collect())
                },
            )?;
            compare(&topic::<HeightEst>(m)?, &out)
        }
        Stage::Controller => {
            // the commands, each applied on the tick its ack says the commander applied it
            let commands: HashMap<u64, Command> = topic::<Command>(m)?
                .into_iter()
                .map(|c| (c.id, c))
                .collect();
            let mut applied: HashMap<u64, Vec<Command>> = HashMap::new();
            for a in topic::<CommandAck>(m)? {
                if let Some(c) = commands.get(&a.id) {
                    applied.entry(a.header.tick).or_default().push(*c);
                }
            }
            let out = over_segments(
                &segs,
                || controller::Controller::new(&cfg),
                |m| {
                    // from the first setpoint with a height estimate before it, as a restarted
                    // controller resumes (the height arrives at a lower rate)
                    let heights = topic::<HeightEst>(m)?;
                    let Some(h0) = heights.first().map(|h| h.header.tick) else {
                        return Ok(None);
                    };
                    let Some(sp) = topic::<Setpoint>(m)?
                        .into_iter()
                        .find(|s| s.header.tick >= h0)
                    else {
                        return Ok(None);
                    };
                    let k = sp.header.tick;
                    let height = heights.iter().filter(|h| h.header.tick <= k).last();
                    Ok(Some((controller::Controller::resume(&cfg, &sp, height), k)))
                },
                |s, m, a| {
                    let height: HashMap<u64, HeightEst> = topic::<HeightEst>(m)?
                        .into_iter()
                        .map(|r| (r.header.tick, r))
                        .collect();
                    let battery = by_tick(topic::<Battery>(m)?);
                    Ok(topic::<AttitudeEst>(m)?
                        .iter()
                        .filter(|x| a.has(x.header.tick))
                        .map(|x| {
                            let k = x.header.tick;
                            for c in applied.get(&k).into_iter().flatten() {
                                s.command(c, k);
                            }
                            s.step(x, height.get(&k), battery.get(&k)).thrust_moments
                        })
                        .collect())
                },
            )?;
            compare(&topic::<ThrustMoments>(m)?, &out)
        }
        Stage::Mixer => {
            let out = over_segments(
                &segs,
                || mixer::Mixer::new(&cfg),
                |m| {
                    Ok(first::<MotorPwm>(m)?
                        .map(|o| (mixer::Mixer::resume(&cfg, &o), o.header.tick)))
                },
                |s, m, a| {
                    let battery = by_tick(topic::<Battery>(m)?);
                    Ok(topic::<ThrustMoments>(m)?
                        .iter()
                        .filter(|x| a.has(x.header.tick))
                        .map(|x| s.step(x, battery.get(&x.header.tick)))
                        .collect())
                },
            )?;
            compare(&topic::<MotorPwm>(m)?, &out)
        }
        other => bail!(
            "`{}` is not a stage of the stack (sensors, attitude, heightflow, controller, mixer)",
            other.name()
        ),
    };
    if compared == 0 {
        bail!(
            "the recording has no outputs of `{}` to compare",
            stage.name()
        );
    }
    Ok(StageReplay {
        stage,
        compared,
        divergence,
    })
}

/// Re-publishes every recorded topic over iceoryx2 in recorded order, as fast as possible or
/// at recorded speed. Returns the number of messages published.
pub fn republish(path: &Path, args: &CommonArgs, realtime: bool) -> Result<u64> {
    let read = read_run(path)?;
    if let Some(e) = &read.error {
        eprintln!("flightctl: warning: {e}; replaying what was readable");
    }
    let mut rt = Runtime::new(Stage::Plant, args)?;
    // a publisher per recorded topic, but for the lifecycle (a running supervisor's own) and
    // the observers' acknowledgements
    let mut outs: Vec<Box<dyn Republish>> = Vec::new();
    macro_rules! publishers {
        ($($t:path),*) => {
            $(
                let name = <$t as Message>::TOPIC.name;
                if name != STAGE_STATUS.name && name != OBSERVER_ACK.name {
                    outs.push(Box::new(rt.publisher::<$t>()?));
                }
            )*
        };
    }
    ipc_types::with_message_types!(publishers);
    runtime::signals::install();
    let t0 = runtime::pacing::now_ns();
    let first = read.messages.first().map(|m| m.log_time).unwrap_or(0);
    let mut n = 0;
    // (a loop of its own: the real-time priority the plant would have, if asked for)
    rt.enter_realtime();
    for m in &read.messages {
        if runtime::signals::terminated() {
            break;
        }
        if realtime {
            runtime::pacing::sleep_until(t0 + (m.log_time - first));
        }
        let Some(out) = outs.iter_mut().find(|o| o.topic() == m.topic) else {
            continue;
        };
        out.republish(&m.data)?;
        n += 1;
    }
    Ok(n)
}

/// A publisher of one topic that takes a recorded message's bytes.
trait Republish {
    fn topic(&self) -> &'static str;
    fn republish(&mut self, data: &[u8]) -> Result<()>;
}

impl<T: Message> Republish for Output<T> {
    fn topic(&self) -> &'static str {
        T::TOPIC.name
    }
    fn republish(&mut self, data: &[u8]) -> Result<()> {
        self.publish(decode::<T>(data)?)
    }
}
