//! The lockstep join: samples of one input queued by tick ([`Pending`]) and joined with the
//! primary input's tick ([`Pending::join`], [`Join`]); in real time, a short wait for a
//! secondary sample that is due ([`DueWait`]).

use crate::observer::is_observer;
use crate::pacing;
use crate::ports::Input;
use crate::runtime::Runtime;
use crate::settings;
use crate::spin::realtime_ns;
use crate::wake::Wake;
use crate::Clock;
use anyhow::Result;
use ipc_types::{topic_index, Message};
use std::collections::VecDeque;

/// Samples of one input waiting to be joined with others by tick.
pub struct Pending<T: Message> {
    q: VecDeque<T>,
    /// The newest tick taken out: a sample of this tick or older is a repeat (two writers in a
    /// hand-over, or history re-delivered by a restarted publisher) and is dropped.
    taken: Option<u64>,
    repeats: u64,
}

impl<T: Message> Default for Pending<T> {
    fn default() -> Self {
        Pending {
            q: VecDeque::new(),
            taken: None,
            repeats: 0,
        }
    }
}

impl<T: Message> Pending<T> {
    /// Queues a sample in tick order. A sample of a tick already queued or already taken out is
    /// a repeat and is dropped: a stage must never step a tick twice (a repeated primary sample
    /// would wait forever for a secondary sample already consumed). Samples of two writers (the
    /// old and the new instance around a hand-over) may arrive out of order: they are sorted
    /// in. Returns whether the sample was kept.
    pub fn push(&mut self, m: T) -> bool {
        let t = m.header().tick;
        if self.taken.is_some_and(|n| t <= n) {
            self.repeats += 1;
            return false;
        }
        // almost always the newest: found at the back
        let at = self
            .q
            .iter()
            .rposition(|x| x.header().tick <= t)
            .map_or(0, |i| i + 1);
        if at > 0 && self.q[at - 1].header().tick == t {
            self.repeats += 1;
            return false;
        }
        self.q.insert(at, m);
        true
    }
    /// Samples dropped as repeats.
    pub fn repeats(&self) -> u64 {
        self.repeats
    }
    pub fn front_tick(&self) -> Option<u64> {
        self.q.front().map(|m| m.header().tick)
    }
    /// The newest queued tick.
    pub fn back_tick(&self) -> Option<u64> {
        self.q.back().map(|m| m.header().tick)
    }
    /// The newest tick received: queued, or already taken out.
    pub fn newest_tick(&self) -> Option<u64> {
        self.back_tick().max(self.taken)
    }
    pub fn pop(&mut self) -> Option<T> {
        let m = self.q.pop_front()?;
        self.taken = Some(m.header().tick);
        Some(m)
    }
    pub fn is_empty(&self) -> bool {
        self.q.is_empty()
    }
    /// Removes every sample up to `tick` and returns the newest of them.
    pub fn newest_upto(&mut self, tick: u64) -> Option<T> {
        let mut best = None;
        while self.front_tick().is_some_and(|t| t <= tick) {
            best = self.pop();
        }
        best
    }
    /// Drops samples older than `tick`.
    pub fn drop_before(&mut self, tick: u64) {
        while self.front_tick().is_some_and(|t| t < tick) {
            self.pop();
        }
    }
    /// Whether [`Pending::join`] at `tick` would be ready, without taking anything: a stage
    /// with several secondary inputs asks every one before it joins any, so that a sample of
    /// one is never taken while another is still on its way (it would then be gone when the
    /// stage tries again).
    pub fn ready(&mut self, tick: u64, clock: Clock) -> bool {
        match clock {
            Clock::Lockstep => {
                self.drop_before(tick);
                self.front_tick() == Some(tick) || !T::TOPIC.due(tick)
            }
            Clock::Realtime => true,
        }
    }

    /// For a secondary input at tick `tick` of the primary:
    /// `Ready(Some)` — the sample of that tick; `Ready(None)` — not due (or, in real time, not
    /// there: use none); `Wait` — due in lockstep but not arrived yet.
    pub fn join(&mut self, tick: u64, clock: Clock) -> Join<T> {
        let due = T::TOPIC.due(tick);
        match clock {
            Clock::Lockstep => {
                self.drop_before(tick);
                match self.front_tick() {
                    Some(t) if t == tick => Join::Ready(self.pop()),
                    _ if !due => Join::Ready(None),
                    _ => Join::Wait,
                }
            }
            // the newest sample not after `tick`
            Clock::Realtime => Join::Ready(self.newest_upto(tick)),
        }
    }
}

pub enum Join<T> {
    Ready(Option<T>),
    Wait,
}

/// `QUAD_DUE_WAIT_US` (default 200, at most 1000; 0: off): how long, in real time, a stage
/// waits for a secondary input's sample of a tick on which one is due ([`DueWait`]).
pub fn due_wait_ns(clock: Clock) -> u64 {
    realtime_ns(clock, settings::due_wait_us)
}

/// Real time: a short wait for a secondary input whose producer runs beside the stage on the
/// same upstream sample (the controller's height: heightflow steps on the attitude estimate
/// the controller steps on), so that a step finds the sample of its tick as lockstep's join
/// does, instead of whichever the race left (without the wait, the height of a due tick was
/// often not there yet). Bounded: after a wait that
/// ran out (the producer is gone or behind), it does not wait again until the producer has
/// sent something newer. Lockstep's join waits by itself: there this does nothing.
pub struct DueWait {
    budget_ns: u64,
    /// The newest tick received when a wait last ran out: no waiting until a newer one comes.
    gave_up_at: Option<Option<u64>>,
    waits: u64,
    ran_out: u64,
}

/// How long [`DueWait`] polls before it sleeps on the input's doorbell: a producer stepping on
/// the other CPU is done within it; one that was asleep or shares our CPU gets it meanwhile.
const DUE_SPIN_NS: u64 = 30_000;

impl DueWait {
    pub fn new(clock: Clock) -> DueWait {
        DueWait::with_budget(due_wait_ns(clock))
    }

    pub fn with_budget(budget_ns: u64) -> DueWait {
        DueWait {
            budget_ns,
            gave_up_at: None,
            waits: 0,
            ran_out: 0,
        }
    }

    /// Before the join of `tick`: if `input`'s sample of `tick` is due and not yet in `q`,
    /// drains `input` into `q` until it comes or the budget runs out: polling for
    /// [`DUE_SPIN_NS`], then asleep on the input's doorbell (`rt`'s, if it has them).
    pub fn wait<T: Message>(
        &mut self,
        rt: &Runtime,
        input: &Input<T>,
        q: &mut Pending<T>,
        tick: u64,
    ) -> Result<()> {
        let has = |q: &Pending<T>| q.back_tick().is_some_and(|b| b >= tick);
        if self.budget_ns == 0 || !T::TOPIC.due(tick) {
            return Ok(());
        }
        if let Some(at) = self.gave_up_at {
            input.drain_into(q)?;
            if !has(q) && q.newest_tick() <= at {
                return Ok(()); // nothing newer since the last wait ran out
            }
            self.gave_up_at = None;
        }
        if has(q) {
            return Ok(());
        }
        self.waits += 1;
        let start = pacing::now_ns();
        let (spin_until, until) = (
            start + DUE_SPIN_NS.min(self.budget_ns),
            start + self.budget_ns,
        );
        let topic = [topic_index(T::TOPIC)];
        let bells = rt.bells().filter(|_| !is_observer(rt.stage));
        loop {
            // (the doorbell's count before the drain: no lost wake-up, see `bell`)
            let since = bells.map(|b| b.snapshot(&topic));
            if input.pending() == Some(true) {
                input.drain_into(q)?;
                if has(q) {
                    return Ok(());
                }
            }
            let now = pacing::now_ns();
            if now >= until {
                self.ran_out += 1;
                self.gave_up_at = Some(q.newest_tick());
                return Ok(());
            }
            match (bells, &since) {
                (Some(b), Some(since)) if now >= spin_until => {
                    let _ = b.wait_since(&topic, since, until - now);
                }
                // (the producer may share this CPU)
                _ => std::thread::yield_now(),
            }
        }
    }

    /// (waits begun, waits that ran out) so far.
    pub fn counts(&self) -> (u64, u64) {
        (self.waits, self.ran_out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::sweep_shm;
    use crate::testing::{at, lockstep_args};
    use ipc_types::{Header, ImuCal, Stage};
    use std::time::Duration;

    /// The real-time wait for a due secondary sample: none on a tick where nothing is due or
    /// the sample is already queued; a sample that comes during the wait ends it; a wait that
    /// runs out is not repeated until the producer sends something newer.
    #[test]
    fn a_due_sample_is_waited_for_a_while_and_a_silent_producer_only_once() {
        use ipc_types::HeightEst;
        let pipeline = format!("duewait-{}", std::process::id());
        let h = |tick: u64| HeightEst {
            header: Header::at(tick),
            ..Default::default()
        };
        let rx = Runtime::new(Stage::Controller, &lockstep_args(&pipeline, 1)).unwrap();
        let input = rx.subscriber::<HeightEst>(64, 0).unwrap();
        let tx = Runtime::new(Stage::Heightflow, &lockstep_args(&pipeline, 2)).unwrap();
        let mut out = tx.publisher::<HeightEst>().unwrap();
        let _ = input.pending(); // connected
        let mut q = Pending::default();
        // off in lockstep (its join waits by itself)
        assert_eq!(DueWait::new(Clock::Lockstep).budget_ns, 0);
        let mut w = DueWait::with_budget(20_000_000_000);
        assert!(HeightEst::TOPIC.due(10) && !HeightEst::TOPIC.due(11));
        // nothing due at 11, and the sample of 10 already queued: no wait
        w.wait(&rx, &input, &mut q, 11).unwrap();
        out.publish(h(10)).unwrap();
        input.drain_into(&mut q).unwrap();
        w.wait(&rx, &input, &mut q, 10).unwrap();
        assert_eq!(w.counts(), (0, 0));
        // the sample of 15 comes during the wait (from another thread, after 50 ms)
        let (go, ready) = std::sync::mpsc::channel::<()>();
        let p = pipeline.clone();
        let sender = std::thread::spawn(move || {
            let tx = Runtime::new(Stage::Heightflow, &lockstep_args(&p, 3)).unwrap();
            let mut out = tx.publisher::<HeightEst>().unwrap();
            go.send(()).unwrap();
            std::thread::sleep(Duration::from_millis(50));
            out.publish(h(15)).unwrap();
            std::thread::sleep(Duration::from_millis(200)); // (read before the port goes)
        });
        ready.recv().unwrap();
        w.wait(&rx, &input, &mut q, 15).unwrap();
        let came = q.back_tick();
        sender.join().unwrap();
        assert_eq!(came, Some(15), "the wait ended with the sample of its tick");
        assert_eq!(w.counts(), (1, 0));
        // a silent producer: one wait runs out, the next due tick does not wait (each tick
        // joined as the controller does, which empties the queue)
        q.join(15, Clock::Realtime);
        let mut w = DueWait::with_budget(1_000_000);
        w.wait(&rx, &input, &mut q, 20).unwrap();
        q.join(20, Clock::Realtime);
        assert_eq!(w.counts(), (1, 1));
        // it sends again, late: the sample is joined at 21, and the next due tick waits again
        out.publish(h(20)).unwrap();
        input.drain_into(&mut q).unwrap();
        assert!(matches!(q.join(21, Clock::Realtime), Join::Ready(Some(_))));
        w.wait(&rx, &input, &mut q, 25).unwrap();
        assert_eq!(w.counts(), (2, 2), "waiting again after a newer sample");
        w.wait(&rx, &input, &mut q, 30).unwrap();
        assert_eq!(
            w.counts(),
            (2, 2),
            "no second wait for a producer that ran out"
        );
        // on time again: no wait, and the next due tick waits
        out.publish(h(35)).unwrap();
        w.wait(&rx, &input, &mut q, 35).unwrap();
        assert_eq!(w.counts(), (2, 2));
        q.join(35, Clock::Realtime);
        w.wait(&rx, &input, &mut q, 40).unwrap();
        assert_eq!(w.counts(), (3, 3));
        drop((input, out, rx, tx));
        sweep_shm(&pipeline);
    }
    #[test]
    fn pending_sorts_in_and_drops_repeats() {
        let mut q = Pending::<ImuCal>::default();
        assert!(q.push(at(10)));
        assert!(q.push(at(12)));
        // the new instance of a hand-over sending tick 12 again; the old one's 11 arriving late
        assert!(!q.push(at(12)));
        assert!(q.push(at(11)));
        assert!(!q.push(at(10)));
        assert_eq!(q.repeats(), 2);
        assert_eq!(q.pop().unwrap().header.tick, 10);
        // a tick older than one taken out is a repeat, even if never queued
        assert!(!q.push(at(9)));
        assert!(q.push(at(13)));
        let ticks: Vec<u64> = std::iter::from_fn(|| q.pop().map(|m| m.header.tick)).collect();
        assert_eq!(ticks, [11, 12, 13]);
        // history re-delivered later: repeats
        assert!(!q.push(at(12)));
        assert!(!q.push(at(13)));
        assert!(q.push(at(14)));
        assert_eq!(q.repeats(), 5);
    }
    #[test]
    fn lockstep_join_waits_only_for_a_due_sample() {
        let mut q = Pending::<ImuCal>::default();
        q.push(at(5));
        q.push(at(7));
        assert!(matches!(q.join(5, Clock::Lockstep), Join::Ready(Some(m)) if m.header.tick == 5));
        assert!(matches!(q.join(6, Clock::Lockstep), Join::Wait));
        assert!(matches!(q.join(7, Clock::Lockstep), Join::Ready(Some(_))));
    }

    #[test]
    fn readiness_takes_nothing_so_a_second_input_can_be_waited_for() {
        use ipc_types::{Battery, HeightEst};
        // two secondaries due at tick 10: the height is there, the battery not yet
        let (mut h, mut b) = (
            Pending::<HeightEst>::default(),
            Pending::<Battery>::default(),
        );
        h.push(HeightEst {
            header: Header::at(10),
            ..Default::default()
        });
        assert!(h.ready(10, Clock::Lockstep));
        assert!(!b.ready(10, Clock::Lockstep));
        // asking took nothing: the height is still there when the battery comes
        assert!(h.ready(10, Clock::Lockstep));
        b.push(Battery {
            header: Header::at(10),
            ..Default::default()
        });
        assert!(b.ready(10, Clock::Lockstep));
        assert!(matches!(h.join(10, Clock::Lockstep), Join::Ready(Some(_))));
        assert!(matches!(b.join(10, Clock::Lockstep), Join::Ready(Some(_))));
        // not due: ready without a sample; real time: always
        assert!(b.ready(11, Clock::Lockstep) && h.ready(12, Clock::Realtime));
    }
}
