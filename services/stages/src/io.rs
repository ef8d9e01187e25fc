//! A stage's inputs and outputs as tuples of message types: [`Inputs`] (the secondary inputs
//! joined by tick, the real-time extras) and [`Outputs`] (what one step publishes), so that the
//! shell ([`crate::shell`]) handles any number of them in the table's order.

use crate::shell::{last, valid, BUF};
use anyhow::Result;
use ipc_types::{Message, Stage, TopicSpec};
use runtime::{Clock, DueWait, Input, Join, Output, Pending, Runtime, Wake};
use std::path::Path;

/// A tuple of input message types, in the stage table's order.
pub trait Inputs {
    /// One subscriber per input.
    type Ports;
    /// One [`Pending`] queue per input.
    type Queues: Default;
    /// One sample (or none) per input: a join, or the last samples a state resumes with.
    type Samples;
    /// Every sample taken off each input.
    type Taken;
    fn topics() -> Vec<&'static TopicSpec>;
    /// Subscribes to every input, asking for `history(topic)` past samples.
    fn open(rt: &Runtime, history: fn(&TopicSpec) -> usize) -> Result<Self::Ports>;
    fn wakers(p: &Self::Ports) -> Vec<&dyn Wake>;
    /// Drains every input into its queue, in order; the samples kept.
    fn drain(p: &Self::Ports, q: &mut Self::Queues) -> Result<usize>;
    /// Takes every waiting sample, without queueing.
    fn take_all(p: &Self::Ports) -> Result<Self::Taken>;
    /// Samples lost to overwriting, over every input.
    fn lost(p: &Self::Ports) -> u64;
    /// Whether every input has a sample queued from tick `j + 1` on (or older).
    fn at_hand(q: &Self::Queues, j: u64) -> bool;
    /// Real time: waits for the due sample of `k` of the inputs that have a wait.
    fn wait_due(
        p: &Self::Ports,
        q: &mut Self::Queues,
        waits: &mut [Option<DueWait>],
        rt: &Runtime,
        k: u64,
    ) -> Result<()>;
    /// [`Pending::ready`] of every input (asked in order, until one is not).
    fn ready(q: &mut Self::Queues, k: u64, clock: Clock) -> bool;
    /// Joins every input at `k`; only after [`Inputs::ready`].
    fn join(q: &mut Self::Queues, k: u64, clock: Clock) -> Self::Samples;
    /// Samples that fail validation become none (and are counted).
    fn valid(rt: &mut Runtime, s: Self::Samples) -> Self::Samples;
    fn drop_before(q: &mut Self::Queues, tick: u64);
    /// Removes every queued sample up to `j`; the newest of each input.
    fn newest_upto(q: &mut Self::Queues, j: u64) -> Self::Samples;
    /// The samples the supervisor saved for `stage` in its resume files.
    fn resume(dir: Option<&Path>, stage: Stage) -> Result<Self::Samples>;
}

macro_rules! inputs {
    ($($i:tt $T:ident),*) => {
        #[allow(unused_variables, unused_mut, clippy::unused_unit)]
        impl<$($T: Message),*> Inputs for ($($T,)*) {
            type Ports = ($(Input<$T>,)*);
            type Queues = ($(Pending<$T>,)*);
            type Samples = ($(Option<$T>,)*);
            type Taken = ($(Vec<$T>,)*);
            fn topics() -> Vec<&'static TopicSpec> {
                vec![$($T::TOPIC),*]
            }
            fn open(rt: &Runtime, history: fn(&TopicSpec) -> usize) -> Result<Self::Ports> {
                Ok(($(rt.subscriber::<$T>(BUF, history($T::TOPIC))?,)*))
            }
            fn wakers(p: &Self::Ports) -> Vec<&dyn Wake> {
                vec![$(&p.$i as &dyn Wake),*]
            }
            fn drain(p: &Self::Ports, q: &mut Self::Queues) -> Result<usize> {
                let mut n = 0;
                $(n += p.$i.drain_into(&mut q.$i)?;)*
                Ok(n)
            }
            fn take_all(p: &Self::Ports) -> Result<Self::Taken> {
                Ok(($(std::iter::from_fn(|| p.$i.take().transpose())
                    .collect::<Result<Vec<$T>>>()?,)*))
            }
            fn lost(p: &Self::Ports) -> u64 {
                0 $(+ p.$i.lost())*
            }
            fn at_hand(q: &Self::Queues, j: u64) -> bool {
                true $(&& q.$i.front_tick().is_some_and(|f| f <= j + 1))*
            }
            fn wait_due(
                p: &Self::Ports,
                q: &mut Self::Queues,
                waits: &mut [Option<DueWait>],
                rt: &Runtime,
                k: u64,
            ) -> Result<()> {
                $(if let Some(w) = waits[$i].as_mut() {
                    w.wait(rt, &p.$i, &mut q.$i, k)?;
                })*
                Ok(())
            }
            fn ready(q: &mut Self::Queues, k: u64, clock: Clock) -> bool {
                true $(&& q.$i.ready(k, clock))*
            }
            fn join(q: &mut Self::Queues, k: u64, clock: Clock) -> Self::Samples {
                ($(match q.$i.join(k, clock) {
                    Join::Ready(m) => m,
                    Join::Wait => unreachable!("every input was ready"),
                },)*)
            }
            fn valid(rt: &mut Runtime, s: Self::Samples) -> Self::Samples {
                ($(s.$i.filter(|m| valid(rt, m)),)*)
            }
            fn drop_before(q: &mut Self::Queues, tick: u64) {
                $(q.$i.drop_before(tick);)*
            }
            fn newest_upto(q: &mut Self::Queues, j: u64) -> Self::Samples {
                ($(q.$i.newest_upto(j),)*)
            }
            fn resume(dir: Option<&Path>, stage: Stage) -> Result<Self::Samples> {
                Ok(($(last::<$T>(dir, stage)?,)*))
            }
        }
    };
}

inputs!();
inputs!(0 A);
inputs!(0 A, 1 B);

/// The outputs of one step as a tuple of message types, in publishing order; the first is the
/// stage's state.
pub trait Outputs {
    type Ports;
    type State: Message;
    fn topics() -> Vec<&'static TopicSpec>;
    fn open(rt: &Runtime) -> Result<Self::Ports>;
    /// The state output of this step.
    fn state(&self) -> &Self::State;
    /// Publishes every output, in order.
    fn publish(self, p: &mut Self::Ports) -> Result<()>;
    /// Shadow mode: keeps outputs instead of sending them ([`Output::hold`]).
    fn hold(p: &mut Self::Ports);
    /// Ends shadow mode at the hand-over tick ([`Output::release`]).
    fn release(p: &mut Self::Ports, from: u64) -> Result<()>;
    /// Connects new subscribers and hands them the history ([`Output::refresh`]).
    fn refresh(p: &Self::Ports);
}

macro_rules! outputs {
    ($s:tt $S:ident $(, $i:tt $T:ident)*) => {
        impl<$S: Message $(, $T: Message)*> Outputs for ($S, $($T,)*) {
            type Ports = (Output<$S>, $(Output<$T>,)*);
            type State = $S;
            fn topics() -> Vec<&'static TopicSpec> {
                vec![$S::TOPIC $(, $T::TOPIC)*]
            }
            fn open(rt: &Runtime) -> Result<Self::Ports> {
                Ok((rt.publisher::<$S>()?, $(rt.publisher::<$T>()?,)*))
            }
            fn state(&self) -> &$S {
                &self.$s
            }
            fn publish(self, p: &mut Self::Ports) -> Result<()> {
                p.$s.publish(self.$s)?;
                $(p.$i.publish(self.$i)?;)*
                Ok(())
            }
            fn hold(p: &mut Self::Ports) {
                p.$s.hold();
                $(p.$i.hold();)*
            }
            fn release(p: &mut Self::Ports, from: u64) -> Result<()> {
                p.$s.release(from)?;
                $(p.$i.release(from)?;)*
                Ok(())
            }
            fn refresh(p: &Self::Ports) {
                p.$s.refresh();
                $(p.$i.refresh();)*
            }
        }
    };
}

outputs!(0 A);
outputs!(0 A, 1 B, 2 C);
