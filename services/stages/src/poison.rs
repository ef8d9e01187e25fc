//! `quad-stage poison --topic NAME`: a fault injector for the reliability tests. Beside the
//! topic's real writer (every topic allows two publishers), it publishes copies of the newest
//! real sample with one floating-point field replaced by NaN, ±Inf or an absurd magnitude,
//! cycling over every f64 field of the payload and every bad value. Each copy is stamped with
//! the topic's due tick after next and sent at once (a real sample that came while it was being
//! made is poisoned instead), a whole period ahead of the real writer's sample of that tick: to a consumer it is the writer's own sample gone bad (consumers step
//! each tick once and drop the late real sample as a repeat). A copy stamped with the next due
//! tick would race the real sample of that tick, and a consumer that takes both in one read
//! (a slow one, a Python stage) cannot tell which came first: the publishers' order is
//! iceoryx2's, not the arrival's. The consumers must reject
//! them (counted, logged once per burst, REJECTED_INPUT on the lifecycle topic) and hold their
//! last good state or their failsafe.
//!
//! Prints a JSON report on stdout: how many samples it published, how many of them fail the
//! message's `validate()` (the ones a consumer must reject) and which fields `validate()` does
//! not check (poison there is the consumer's own business).

use anyhow::{anyhow, bail, Result};
use clap::Parser;
use ipc_types::schema::FieldKind;
use ipc_types::*;
use runtime::{CommonArgs, Runtime, Wake};
use std::time::{Duration, Instant};

#[derive(Debug, Parser)]
#[command(
    name = "quad-stage poison",
    about = "Publishes NaN, ±Inf and absurd values into one topic beside its real writer"
)]
struct Args {
    /// Always `poison` (the multi-call binary's first argument).
    #[arg(hide = true)]
    _poison: String,
    /// The topic, e.g. quad/imu.
    #[arg(long)]
    topic: String,
    /// Poisoned samples to publish (default: one round, every f64 field with every bad value).
    #[arg(long)]
    count: Option<usize>,
    /// Pause between two poisoned samples, ms.
    #[arg(long, default_value_t = 20)]
    period_ms: u64,
    /// Give up when the real writer published nothing for this long, s.
    #[arg(long, default_value_t = 30.0)]
    wait_s: f64,
    #[command(flatten)]
    common: CommonArgs,
}

/// The bad values, in the order they are used.
pub const VALUES: [f64; 5] = [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1.0e300, -1.0e9];

/// Entry point from `quad-stage poison ...`.
pub fn main() {
    let args = Args::parse();
    match run(&args) {
        Ok(report) => println!("{report}"),
        Err(e) => {
            eprintln!("quad-stage poison: error: {e:#}");
            std::process::exit(1);
        }
    }
}

fn run(args: &Args) -> Result<serde_json::Value> {
    let t = args.topic.as_str();
    macro_rules! on {
        ($($ty:ty),*) => {
            $(if t == <$ty>::TOPIC.name { return poison::<$ty>(args); })*
        };
    }
    on!(
        RawImu,
        Range,
        Flow,
        ImuCal,
        AttitudeEst,
        HeightEst,
        ThrustMoments,
        MotorPwm,
        Setpoint
    );
    bail!(
        "no input topic `{t}` (quad/raw_imu, quad/range, quad/flow, quad/imu, quad/attitude, \
         quad/height, quad/thrust_moments, quad/motor_pwm, quad/setpoint)"
    )
}

/// Word indices (8-byte words of the message) and names of the payload's f64 fields.
fn f64_fields<T: Message>() -> Vec<(usize, String)> {
    ipc_types::schema::flat_fields::<T>()
        .into_iter()
        .filter(|(name, kind, _)| matches!(kind, FieldKind::F64) && !name.starts_with("header"))
        .map(|(name, _, i)| (i, name))
        .collect()
}

fn poison<T: Message>(args: &Args) -> Result<serde_json::Value> {
    // an instance id no supervisor hands out; the node is named after the topic's writer
    let common = CommonArgs {
        instance: 9_000_000 + std::process::id() as u64,
        ..args.common.clone()
    };
    let mut rt = Runtime::new(T::TOPIC.writer, &common)?;
    let input = rt.subscriber::<T>(16, 1)?;
    let mut output = rt.publisher::<T>()?;
    // (a loop of its own: the real-time priority its writer would have, if asked for)
    rt.enter_realtime();
    let fields = f64_fields::<T>();
    if fields.is_empty() {
        bail!("{}: no f64 field to poison", T::TOPIC.name);
    }
    let count = args.count.unwrap_or(fields.len() * VALUES.len());
    let mut newest: Option<T> = None;
    let (mut published, mut invalid) = (0usize, 0usize);
    let mut unchecked = std::collections::BTreeSet::new();
    let mut last_real = Instant::now();
    while published < count {
        // wait for a fresh real sample (its successor is a whole period away)
        let mut fresh = false;
        while !fresh {
            while let Some(m) = input.take()? {
                if m.header().instance_id != common.instance {
                    newest = Some(m);
                    last_real = Instant::now();
                    fresh = true;
                }
            }
            if fresh || last_real.elapsed().as_secs_f64() > args.wait_s {
                break;
            }
            let _ = input
                .listener()
                .timed_wait(|_| {}, Duration::from_millis(10));
        }
        if last_real.elapsed().as_secs_f64() > args.wait_s {
            bail!(
                "{}: the real writer published nothing for {} s",
                T::TOPIC.name,
                args.wait_s
            );
        }
        if let Some(real) = newest {
            let (word, name) = &fields[published % fields.len()];
            let value = VALUES[(published / fields.len()) % VALUES.len()];
            let mut bytes = as_bytes(&real).to_vec();
            bytes[word * 8..word * 8 + 8].copy_from_slice(&value.to_le_bytes());
            let mut bad: T = from_bytes(&bytes).ok_or_else(|| anyhow!("layout"))?;
            let h = bad.header_mut();
            let next = (h.tick + 1..).filter(|t| T::TOPIC.due(*t)).nth(1).unwrap();
            h.sim_time_ns += (next - h.tick) * TICK_NS;
            h.tick = next;
            // a real sample that came meanwhile (this process descheduled since it read one):
            // poison that one instead, so that the copy still leads the real sample of its tick
            let mut newer = None;
            while let Some(m) = input.take()? {
                if m.header().instance_id != common.instance {
                    newer = Some(m);
                }
            }
            if let Some(m) = newer {
                newest = Some(m);
                last_real = Instant::now();
                continue;
            }
            if bad.validate().is_err() {
                invalid += 1;
            } else {
                unchecked.insert(name.clone());
            }
            output.publish(bad)?;
            published += 1;
            newest = None; // the next one poisons a newer sample
        }
        std::thread::sleep(Duration::from_millis(args.period_ms));
    }
    Ok(serde_json::json!({
        "topic": T::TOPIC.name,
        "published": published,
        "invalid": invalid,
        "fields": fields.iter().map(|(_, n)| n.clone()).collect::<Vec<_>>(),
        "unchecked_fields": unchecked.into_iter().collect::<Vec<_>>(),
    }))
}
