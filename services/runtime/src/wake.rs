//! What wakes a stage: the [`Wake`] trait its inputs implement (a listener for the WaitSet, a
//! doorbell, a shared-memory check for polling), inputs that never complete a step on their own
//! ([`Passive`]), a primary input that wakes its stage only on an output's due ticks
//! ([`OnDueTicks`]), and whether this process has doorbells at all ([`bells_enabled`]).

use crate::bell;
use crate::runtime::Runtime;
use crate::settings;
use crate::Clock;
use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use ipc_types::*;
use std::cell::Cell;
use std::time::Duration;

/// Something the WaitSet can wake on.
pub trait Wake {
    fn listener(&self) -> &Listener<ipc::Service>;
    /// Whether a sample is waiting, checked in shared memory without a system call (`None`:
    /// cannot tell; the loop then never spins on this input set).
    fn pending(&self) -> Option<bool> {
        None
    }
    /// Index of the input's topic in [`TOPICS`] (its doorbell), if it is one.
    fn topic(&self) -> Option<usize> {
        None
    }
    /// Whether a sample of this input can complete a step (default). A stage sleeping on
    /// doorbells is woken only by those: see [`Passive`].
    fn triggers(&self) -> bool {
        true
    }
}

/// An input that never completes a step on its own, because in lockstep its sample of a tick
/// always comes before another input's (the plant's range and flow before the attitude
/// estimate that the height/flow estimator steps on). Its doorbell does not wake the stage,
/// which saves a turn that would find the tick incomplete; it is still drained on every step,
/// and the WaitSet (real time, fallback) still wakes on it.
pub struct Passive<'a>(pub &'a dyn Wake);

impl Wake for Passive<'_> {
    fn listener(&self) -> &Listener<ipc::Service> {
        self.0.listener()
    }
    fn pending(&self) -> Option<bool> {
        self.0.pending()
    }
    fn topic(&self) -> Option<usize> {
        self.0.topic()
    }
    fn triggers(&self) -> bool {
        false
    }
}

/// A primary input that, in lockstep, wakes its stage only on the ticks where `output` is due
/// (its due-tick doorbell, [`bell::DUE`]): the stage steps every sample, but the samples of
/// the other ticks wait in its queue until then, and it takes one turn of the shared CPU in
/// `output`'s period instead of one a tick, with the same results (its outputs come only on
/// those ticks, and its consumers wait only for those). Its `pending` cannot tell a due sample
/// from another, so the loop does not spin on it. In real time (and without a due-tick bell) it
/// is the input itself: there a wake-up from a sleep is the dear part, and the controller waits
/// for heightflow's height ([`crate::DueWait`]).
pub struct OnDueTicks<'a> {
    input: &'a dyn Wake,
    due_bell: Option<usize>,
    /// The input topic's own bell, and the output's period (for [`OnDueTicks::watch`]).
    own: usize,
    period: u64,
    /// The due-tick bell's count and the input bell's when the due-tick bell last moved.
    mark: Cell<Option<(u32, u32)>>,
    warned: Cell<bool>,
}

impl<'a> OnDueTicks<'a> {
    /// `input` (of `input_topic`) for a stage publishing `output`, in `rt`'s clock: the
    /// due-tick bell only in lockstep with doorbells (otherwise the input itself, spin and all).
    pub fn new(
        input: &'a dyn Wake,
        input_topic: &TopicSpec,
        output: &TopicSpec,
        rt: &Runtime,
    ) -> OnDueTicks<'a> {
        OnDueTicks::with_clock(input, input_topic, output, rt.clock, rt.bells().is_some())
    }

    fn with_clock(
        input: &'a dyn Wake,
        input_topic: &TopicSpec,
        output: &TopicSpec,
        clock: Clock,
        bells: bool,
    ) -> OnDueTicks<'a> {
        OnDueTicks {
            input,
            due_bell: (clock == Clock::Lockstep && bells)
                .then(|| bell::due_bell(input_topic, output))
                .flatten(),
            own: topic_index(input_topic),
            period: output.divider.max(1),
            mark: Cell::new(None),
            warned: Cell::new(false),
        }
    }

    /// Called on every turn: warns once when the input's publisher rings its own bell but not
    /// the due-tick one (a binary built without due-tick bells, which leaves this stage to
    /// wake on its 20 ms timeout).
    pub fn watch(&self, rt: &Runtime) {
        let (Some(slot), Some(b)) = (self.due_bell, rt.bells()) else {
            return;
        };
        let (due, own) = (b.count(slot), b.count(self.own));
        match self.mark.get() {
            Some((d, o)) if d == due => {
                if own.wrapping_sub(o) as u64 > 4 * self.period && !self.warned.replace(true) {
                    tracing::warn!(
                        "{}: its input {} rings its doorbell but not the due-tick one (a publisher built without due-tick doorbells): this stage wakes only on its timeout, and the run slows down; rebuild that stage against the same tree",
                        rt.stage.name(),
                        TOPICS[self.own].name,
                    );
                }
            }
            _ => self.mark.set(Some((due, own))),
        }
    }
}

impl Wake for OnDueTicks<'_> {
    fn listener(&self) -> &Listener<ipc::Service> {
        self.input.listener()
    }
    fn pending(&self) -> Option<bool> {
        match self.due_bell {
            Some(_) => None,
            None => self.input.pending(),
        }
    }
    fn topic(&self) -> Option<usize> {
        self.due_bell.or_else(|| self.input.topic())
    }
}

/// The longest a stage sleeps on its doorbells before it looks at its inputs anyway: in
/// lockstep 20 ms, in real time 5 ms (2.5 ticks), so that the input of a publisher that does
/// not ring is at most that late instead of stalling the stage.
pub(crate) fn bell_sleep_max(clock: Clock) -> Duration {
    match clock {
        Clock::Lockstep => Duration::from_millis(20),
        _ => Duration::from_millis(5),
    }
}

/// Doorbells are on unless `QUAD_BELLS=0`.
pub fn bells_enabled() -> bool {
    settings::bells()
}

/// The pipeline's doorbells, if enabled and the kernel has them; in real time too: a hop
/// through the WaitSet is a datagram, an `epoll_wait` and a `recvfrom`, through a doorbell one
/// `futex` wake, which shortens the real-time sensor→actuator latency.
pub(crate) fn open_bells(pipeline: &str) -> Option<std::sync::Arc<bell::Bells>> {
    if !bells_enabled() {
        return None;
    }
    match bell::Bells::open(pipeline) {
        Ok(b) => Some(std::sync::Arc::new(b)),
        Err(e) => {
            tracing::debug!("no doorbells ({e:#}): waiting in the WaitSet");
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::sweep_shm;
    use crate::testing::lockstep_args;

    /// The due-tick doorbell: an attitude estimate rings heightflow's bell only on the
    /// ticks where a height is due, and in lockstep heightflow's attitude input sleeps on that
    /// bell (and does not spin); in real time it is the attitude input itself.
    #[test]
    fn attitude_rings_heightflows_due_tick_bell_only_on_height_ticks() {
        use ipc_types::{AttitudeEst, ATTITUDE, HEIGHT};
        let pipeline = format!("duebell-{}", std::process::id());
        let rx = Runtime::new(Stage::Heightflow, &lockstep_args(&pipeline, 1)).unwrap();
        let input = rx.subscriber::<AttitudeEst>(64, 0).unwrap();
        let tx = Runtime::new(Stage::Attitude, &lockstep_args(&pipeline, 2)).unwrap();
        let mut out = tx.publisher::<AttitudeEst>().unwrap();
        let Some(bells) = rx.bells() else {
            eprintln!("no doorbells on this kernel: nothing to test");
            drop((input, out, rx, tx));
            sweep_shm(&pipeline);
            return;
        };
        let wake = OnDueTicks::new(&input, &ATTITUDE, &HEIGHT, &rx);
        let slot = bell::due_bell(&ATTITUDE, &HEIGHT).unwrap();
        assert_eq!(wake.topic(), Some(slot));
        assert_eq!(wake.pending(), None, "the loop does not spin on it");
        let own = topic_index(&ATTITUDE);
        let mut rang = Vec::new();
        for k in 1..=11u64 {
            let before = (bells.snapshot(&[slot]), bells.snapshot(&[own]));
            out.publish(AttitudeEst {
                header: Header::at(k),
                ..Default::default()
            })
            .unwrap();
            let after = (bells.snapshot(&[slot]), bells.snapshot(&[own]));
            assert_ne!(before.1, after.1, "the topic's own bell rings at {k}");
            if before.0 != after.0 {
                rang.push(k);
            }
            wake.watch(&rx);
        }
        assert_eq!(rang, vec![5, 10]);
        assert!(
            !wake.warned.get(),
            "a publisher that rings both is not warned about"
        );
        // a publisher that rings only the topic's own bell (a binary built without due-tick
        // bells): warned
        for _ in 0..25 {
            bells.ring(own);
            wake.watch(&rx);
        }
        assert!(wake.warned.get());
        // real time: the attitude input itself
        let rt_wake = OnDueTicks::with_clock(&input, &ATTITUDE, &HEIGHT, Clock::Realtime, true);
        assert_eq!(rt_wake.topic(), Some(own));
        assert_eq!(rt_wake.pending(), Some(true));
        drop((wake, rt_wake));
        drop((input, out, rx, tx));
        sweep_shm(&pipeline);
    }
}
