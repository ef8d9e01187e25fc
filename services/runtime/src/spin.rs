//! Polling before sleeping: how long a stage polls its inputs, yielding the CPU, before it
//! blocks ([`spin_budget_ns`], `spin_for_input`), and in real time when it wakes ahead of its
//! next input ([`anticipation_ns`], [`Schedule`]).

use crate::handover;
use crate::observer::is_observer;
use crate::pacing;
use crate::placement::stages_share_a_cpu;
use crate::settings;
use crate::wake::Wake;
use crate::Clock;
use ipc_types::{Stage, TICK_NS};

/// Default spin before blocking in lockstep, µs.
pub const SPIN_LOCKSTEP_US: u64 = 50;

/// How long the WaitSet loop polls its inputs (yielding the CPU between polls) before it
/// blocks: `QUAD_SPIN_US`, by default [`SPIN_LOCKSTEP_US`] in lockstep (for a stage with
/// doorbells on the stages' shared CPU: 0, or with `QUAD_HANDOVER=yield` [`SPIN_LOCKSTEP_US`];
/// by default such a stage follows the plant's measurement instead,
/// [`crate::Runtime::follows_handover`])
/// and 0 in real time.
/// While a consumer finds its input by polling, it leaves the event pending, so the producer's
/// `notify` costs no system call and nobody sleeps or is woken.
pub fn spin_budget_ns(clock: Clock, stage: Stage, doorbells: bool) -> u64 {
    let observer = is_observer(stage);
    let default = match clock {
        // sharing one CPU, a stage that polls takes the CPU from the one its input comes from,
        // and with doorbells the woken consumer runs next instead; but where a shared-memory
        // futex wait and wake cost more than a switch by sched_yield, yielding is faster
        // ([`handover`])
        Clock::Lockstep if !observer && stages_share_a_cpu() && doorbells => {
            match handover::fixed() {
                Ok(Some(handover::Handover::Yield)) => SPIN_LOCKSTEP_US,
                _ => 0,
            }
        }
        Clock::Lockstep => SPIN_LOCKSTEP_US,
        _ => 0,
    };
    settings::spin_us(observer).unwrap_or(default) * 1000
}

/// Real time: how long before its next input is due ([`Schedule`]) a stage stops
/// sleeping and polls for it, and how long after it keeps polling before it blocks in the
/// WaitSet (`QUAD_RT_SPIN_US`, default 0: off). The wake-up of a sleeping process (tens of µs
/// on a VM, more under load) then happens before the data arrives instead of after it.
pub fn anticipation_ns(clock: Clock) -> u64 {
    realtime_ns(clock, settings::rt_spin_us)
}

/// A real-time setting in µs (`us`, read only in real time, at most 1000 µs: [`settings`]), in
/// ns; 0 in lockstep.
pub(crate) fn realtime_ns(clock: Clock, us: fn() -> u64) -> u64 {
    match clock {
        Clock::Lockstep => 0,
        Clock::Realtime => us() * 1000,
    }
}

/// Real time: when a stage's primary input of a tick is due, from the plant's schedule rather
/// than from the last arrival. The plant publishes tick k at t0 + k·TICK (absolute sleeps), and
/// the chain can only add delay, so the smallest `arrival − tick·TICK` seen is when an on-time
/// sample arrives. Predicting from the last arrival instead, one late sample (a stall upstream)
/// would shift every later wake-up: the stage sleeps through the next arrivals and walks back
/// ~1 ms a tick, turning a stall of one tick into 5–8 ticks over 250 µs. The minimum
/// is taken over the current and the previous [`Schedule::EPOCH`] observations, so that a
/// schedule that moved later (a restarted plant) is followed within two epochs; one that moved
/// earlier is followed at once.
#[derive(Debug, Default, Clone)]
pub struct Schedule {
    /// min(arrival − tick·TICK) of the previous epoch and of this one so far
    base: Option<i128>,
    epoch_min: Option<i128>,
    epoch_n: u32,
}

impl Schedule {
    pub const EPOCH: u32 = 64;

    /// The primary input of `tick` arrived at `at_ns` (found then; later than its arrival when
    /// found late, which the minimum ignores).
    pub fn observe(&mut self, at_ns: u64, tick: u64) {
        let off = at_ns as i128 - tick as i128 * TICK_NS as i128;
        let min = |a: Option<i128>| Some(a.map_or(off, |m| m.min(off)));
        self.epoch_min = min(self.epoch_min);
        self.base = min(self.base);
        self.epoch_n += 1;
        if self.epoch_n == Self::EPOCH {
            self.base = self.epoch_min.take();
            self.epoch_n = 0;
        }
    }

    /// When the primary input of `tick` is due (none before the first observation).
    pub fn due(&self, tick: u64) -> Option<u64> {
        self.base
            .map(|b| (b + tick as i128 * TICK_NS as i128).max(0) as u64)
    }
}

/// Polls `inputs` for up to `budget_ns`, yielding between polls; true once one has a sample.
pub(crate) fn spin_for_input(inputs: &[&dyn Wake], budget_ns: u64) -> bool {
    if budget_ns == 0 {
        return false;
    }
    let t0 = pacing::now_ns();
    loop {
        for i in inputs {
            match i.pending() {
                Some(true) => return true,
                Some(false) => {}
                None => return false,
            }
        }
        let before = pacing::now_ns();
        if before - t0 > budget_ns {
            return false;
        }
        std::thread::yield_now();
        if pacing::now_ns() - before > YIELD_CONTENDED_NS {
            // another process held the CPU for a while: the machine is oversubscribed, and
            // polling would only take CPU time from it; block instead
            return false;
        }
    }
}

/// A yield that takes longer than this means other work was waiting for the CPU.
const YIELD_CONTENDED_NS: u64 = 250_000;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_late_sample_does_not_move_the_schedule() {
        let t0 = 1_000_000_000u64;
        let on_time = |k: u64| t0 + k * TICK_NS + 30_000;
        let mut s = Schedule::default();
        assert_eq!(s.due(1), None);
        for k in 0..10 {
            s.observe(on_time(k), k);
        }
        assert_eq!(s.due(10), Some(on_time(10)));
        // a stall: tick 10 found 8 ms late, 11–13 in the burst after it
        for k in 10..14 {
            s.observe(t0 + 14 * TICK_NS + 50_000, k);
        }
        assert_eq!(s.due(14), Some(on_time(14)), "still the plant's schedule");
        // a faster chain is followed at once
        s.observe(on_time(14) - 10_000, 14);
        assert_eq!(s.due(15), Some(on_time(15) - 10_000));
    }
    #[test]
    fn a_schedule_that_moved_later_is_followed_within_two_epochs() {
        let mut s = Schedule::default();
        let n = Schedule::EPOCH as u64;
        for k in 0..n {
            s.observe(k * TICK_NS, k);
        }
        // the plant restarted 0.5 ms later in its tick
        for k in n..3 * n {
            s.observe(k * TICK_NS + 500_000, k);
        }
        assert_eq!(s.due(3 * n), Some(3 * n * TICK_NS + 500_000));
    }
}
