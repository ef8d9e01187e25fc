//! `flightctl topic list | hz | echo`: a running pipeline's topics from another terminal, as
//! `ros2 topic` or PX4's `listener` show them. The table (type, rate, writer, readers) comes
//! from ipc-types; the live counts and samples from a [`runtime::peek::Peek`] subscriber in the
//! pipeline's domain; samples are decoded by the same flattened schema as the MCAP recording.

use anyhow::{bail, Result};
use ipc_types::{FieldKind, Message, TopicSpec, STACK, TICK_S, TOPICS};
use runtime::peek::Peek;
use std::time::{Duration, Instant};

#[derive(Debug, clap::Args)]
pub struct TopicArgs {
    #[command(subcommand)]
    pub cmd: TopicCmd,
    #[arg(long, env = "QUAD_PIPELINE", default_value = "quad", global = true)]
    pub pipeline: String,
}

#[derive(Debug, clap::Subcommand)]
pub enum TopicCmd {
    /// Every topic: type, rate, writer and readers (the table), publishers and subscribers now.
    List,
    /// A topic's rate over `--for` seconds, in sim time (samples per tick span) and wall time.
    Hz {
        topic: String,
        #[arg(long = "for", default_value_t = 2.0)]
        seconds: f64,
    },
    /// A topic's samples, one line each, decoded by its schema; `--field` keeps the named
    /// fields (a prefix keeps its parts: `--field euler` gives euler.0, euler.1, euler.2).
    Echo {
        topic: String,
        #[arg(long)]
        field: Vec<String>,
        /// Stop after this many samples.
        #[arg(long, default_value_t = 10)]
        count: usize,
        /// Or after this long, s.
        #[arg(long = "for", default_value_t = 5.0)]
        seconds: f64,
    },
}

/// What to do with a topic, for its message type.
trait OnTopic {
    type Out;
    fn on<T: Message>(self) -> Self::Out;
}

/// Runs `v` for the message type of `topic` (`None`: no topic of that name).
fn dispatch<V: OnTopic>(topic: &str, v: V) -> Option<V::Out> {
    macro_rules! each {
        ($($t:ty),* $(,)?) => {
            $(
                if <$t as Message>::TOPIC.name == topic {
                    return Some(v.on::<$t>());
                }
            )*
        };
    }
    ipc_types::with_message_types!(each);
    None
}

fn spec_of(topic: &str) -> Result<&'static TopicSpec> {
    TOPICS
        .iter()
        .copied()
        .find(|t| t.name == topic)
        .ok_or_else(|| {
            let names: Vec<&str> = TOPICS.iter().map(|t| t.name).collect();
            anyhow::anyhow!("no topic `{topic}` (topics: {})", names.join(", "))
        })
}

/// The flattened fields of a sample: (dotted name, value as text).
pub fn fields<T: Message>(m: &T) -> Vec<(String, String)> {
    let n = std::mem::size_of::<T>() / 8;
    debug_assert_eq!(std::mem::size_of::<T>(), 8 * n);
    // SAFETY: every message is `#[repr(C)]` of 8-byte scalars (ipc_types::python's test checks
    // the offsets), so its bytes are `n` aligned words
    let words: &[u64] = unsafe { std::slice::from_raw_parts(m as *const T as *const u64, n) };
    (T::TOPIC.flat_fields)()
        .into_iter()
        .map(|(name, kind, i)| {
            let w = words[i];
            let v = match kind {
                FieldKind::F64 => format!("{}", f64::from_bits(w)),
                FieldKind::I64 => (w as i64).to_string(),
                _ => w.to_string(),
            };
            (name, v)
        })
        .collect()
}

struct Ports<'a>(&'a str);
impl OnTopic for Ports<'_> {
    type Out = Result<Option<(usize, usize)>>;
    fn on<T: Message>(self) -> Self::Out {
        Ok(Peek::<T>::open(self.0)?.map(|p| p.ports()))
    }
}

fn rate(t: &TopicSpec) -> String {
    match t.divider {
        0 => "event".into(),
        d => format!("{} Hz", ipc_types::BASE_RATE_HZ as u64 / d),
    }
}

fn readers(t: &TopicSpec) -> String {
    let r: Vec<&str> = STACK
        .iter()
        .filter(|s| {
            std::ptr::eq(s.primary, t)
                || s.secondary.iter().any(|x| std::ptr::eq(*x, t))
                || s.realtime.iter().any(|x| std::ptr::eq(*x, t))
        })
        .map(|s| s.name())
        .collect();
    if r.is_empty() {
        "-".into()
    } else {
        r.join(",")
    }
}

fn list(pipeline: &str) -> Result<()> {
    let mut rows = vec![[
        "topic",
        "type",
        "rate",
        "writer",
        "readers",
        "publishers",
        "subscribers",
    ]
    .map(String::from)];
    let mut open = 0;
    for t in TOPICS {
        let ports = dispatch(t.name, Ports(pipeline)).expect("a topic of the table")?;
        open += ports.is_some() as usize;
        let (p, s) = ports.map_or(("-".into(), "-".into()), |(p, s)| {
            (p.to_string(), s.to_string())
        });
        rows.push([
            t.name.to_string(),
            (t.type_name)().to_string(),
            rate(t),
            t.writer.name().to_string(),
            readers(t),
            p,
            s,
        ]);
    }
    print!("{}", crate::columns::render(&rows, &[5, 6]));
    if open == 0 {
        runtime::domain::sweep_if_only_global_mgmt(pipeline);
        bail!("pipeline `{pipeline}` has none of its topics open (is it running?)");
    }
    Ok(())
}

/// Takes samples of `T` for at most `seconds` (or until `f` says stop).
fn watch<T: Message>(pipeline: &str, seconds: f64, mut f: impl FnMut(&T) -> bool) -> Result<()> {
    let Some(peek) = Peek::<T>::open(pipeline)? else {
        runtime::domain::sweep_if_only_global_mgmt(pipeline);
        bail!(
            "topic {} is not open in pipeline `{pipeline}` (is it running?)",
            T::TOPIC.name
        );
    };
    let end = Instant::now() + Duration::from_secs_f64(seconds.max(0.0));
    while Instant::now() < end {
        match peek.take()? {
            Some(m) => {
                if !f(&m) {
                    break;
                }
            }
            None => std::thread::sleep(Duration::from_millis(1)),
        }
    }
    Ok(())
}

struct Hz<'a>(&'a str, f64);
impl OnTopic for Hz<'_> {
    type Out = Result<()>;
    fn on<T: Message>(self) -> Result<()> {
        let (mut n, mut first, mut last) = (0u64, None, 0u64);
        let t0 = Instant::now();
        watch::<T>(self.0, self.1, |m| {
            n += 1;
            first.get_or_insert(m.header().tick);
            last = m.header().tick;
            true
        })?;
        let wall = t0.elapsed().as_secs_f64();
        match first {
            Some(f) if last > f => println!(
                "{}: {:.1} Hz of sim time ({n} samples, ticks {f}..{last}), {:.1} Hz of wall time",
                T::TOPIC.name,
                (n - 1) as f64 / ((last - f) as f64 * TICK_S),
                n as f64 / wall
            ),
            _ => println!(
                "{}: {n} samples in {wall:.1} s (too few for a rate)",
                T::TOPIC.name
            ),
        }
        Ok(())
    }
}

struct Echo<'a> {
    pipeline: &'a str,
    fields: &'a [String],
    count: usize,
    seconds: f64,
}
impl OnTopic for Echo<'_> {
    type Out = Result<()>;
    fn on<T: Message>(self) -> Result<()> {
        let names: Vec<String> = (T::TOPIC.flat_fields)().into_iter().map(|f| f.0).collect();
        let keep = |n: &str| {
            self.fields.is_empty()
                || self
                    .fields
                    .iter()
                    .any(|f| n == f || n.starts_with(&format!("{f}.")))
        };
        if let Some(bad) = self.fields.iter().find(|f| {
            !names
                .iter()
                .any(|n| *n == **f || n.starts_with(&format!("{f}.")))
        }) {
            bail!(
                "{} has no field `{bad}` (fields: {})",
                T::TOPIC.name,
                names.join(", ")
            );
        }
        let mut left = self.count;
        watch::<T>(self.pipeline, self.seconds, |m| {
            let kept: Vec<String> = fields(m)
                .into_iter()
                .filter(|(n, _)| keep(n))
                .map(|(n, v)| format!("{n}={v}"))
                .collect();
            println!("tick {}: {}", m.header().tick, kept.join(" "));
            left -= 1;
            left > 0
        })
    }
}

pub fn run(args: &TopicArgs) -> Result<()> {
    match &args.cmd {
        TopicCmd::List => list(&args.pipeline),
        TopicCmd::Hz { topic, seconds } => {
            spec_of(topic)?;
            dispatch(topic, Hz(&args.pipeline, *seconds)).expect("a topic of the table")
        }
        TopicCmd::Echo {
            topic,
            field,
            count,
            seconds,
        } => {
            spec_of(topic)?;
            if *count == 0 {
                return Ok(());
            }
            dispatch(
                topic,
                Echo {
                    pipeline: &args.pipeline,
                    fields: field,
                    count: *count,
                    seconds: *seconds,
                },
            )
            .expect("a topic of the table")
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_types::{AttitudeEst, Header};

    #[test]
    fn a_sample_decodes_to_its_flattened_fields() {
        let m = AttitudeEst {
            header: Header::at(42),
            euler: [0.5, -0.25, 1.0],
            rho: 0.01,
            ..Default::default()
        };
        let f = fields(&m);
        let get = |n: &str| f.iter().find(|(k, _)| k == n).map(|(_, v)| v.clone());
        assert_eq!(get("header.tick").as_deref(), Some("42"));
        assert_eq!(get("euler.1").as_deref(), Some("-0.25"));
        assert_eq!(get("rho").as_deref(), Some("0.01"));
        assert_eq!(f.len(), (AttitudeEst::TOPIC.flat_fields)().len());
    }

    #[test]
    fn every_topic_of_the_table_has_a_type_to_read_it_with() {
        struct Name;
        impl OnTopic for Name {
            type Out = &'static str;
            fn on<T: Message>(self) -> &'static str {
                T::TOPIC.name
            }
        }
        for t in TOPICS {
            assert_eq!(dispatch(t.name, Name), Some(t.name));
        }
        assert_eq!(dispatch("quad/nothing", Name), None);
        assert!(spec_of("quad/nothing")
            .unwrap_err()
            .to_string()
            .contains("quad/attitude"));
    }
}
