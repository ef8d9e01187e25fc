//! Observers: the processes that watch the pipeline (monitor, recorder, supervisor) rather than
//! fly it. How far the plant may run ahead of them in lockstep ([`observer_window`]), how they
//! wake in batches ([`ObserverBatch`]) and how they wait for the last tick at the end
//! ([`drain_until_complete`]).

use crate::pacing;
use crate::Clock;
use anyhow::Result;
use ipc_types::Stage;
use std::time::Duration;

/// The processes that watch the pipeline (monitor, recorder, supervisor, the MAVLink bridge)
/// rather than fly it: they
/// wake in batches, are pinned with the observers and, but for the monitor (one below the
/// stages, [`crate::rt_priority_of`]), never run under SCHED_FIFO.
pub(crate) fn is_observer(stage: Stage) -> bool {
    matches!(
        stage,
        Stage::Monitor | Stage::Recorder | Stage::Supervisor | Stage::Mavlink
    )
}

/// How long an observer waits after the plant's END for the last tick's stage outputs (it
/// stops as soon as the mixer's command of that tick is in; this bounds the wait when a stage
/// is down).
pub const END_GRACE: Duration = Duration::from_millis(20);

/// An observer after the plant's END: calls `drain` (which takes what came and says whether the
/// last tick is complete) every 200 µs until it returns true or [`END_GRACE`] has passed.
pub fn drain_until_complete(mut drain: impl FnMut() -> Result<bool>) -> Result<()> {
    let start = std::time::Instant::now();
    while !drain()? && start.elapsed() < END_GRACE {
        std::thread::sleep(Duration::from_micros(200));
    }
    Ok(())
}

/// How far the plant may run ahead of the slowest observer in lockstep, in ticks:
/// [`ipc_types::OBSERVER_WINDOW`] (an observer's buffer of [`observer_buffer`] samples fits
/// every topic's `max_buffer`).
pub fn observer_window() -> u64 {
    ipc_types::OBSERVER_WINDOW
}

/// An observer's subscriber buffer: twice the window and a margin, so no sample is overwritten.
pub fn observer_buffer() -> usize {
    2 * observer_window() as usize + 8
}

/// Batching for observers (recorder, monitor) in lockstep: they wake on every truth sample, and
/// a wake-up, drain and acknowledgement per tick cost more than the recording itself (~26 µs
/// per tick in the recorder, mostly context switches). The plant may run
/// [`observer_window`] ticks ahead of an observer, so an observer can instead sleep after each
/// batch and take half the window at a time. The sleep adapts: it grows while a
/// batch holds fewer ticks than the target and shrinks when the plant came close to the window
/// (it may have waited for us). In real time the plant does not wait for observers: they sleep
/// a fixed [`ObserverBatch::REAL_TIME_SLEEP_NS`] after each batch (5 ticks), so that they wake
/// 100 times a second instead of 500 and leave the CPUs to the control chain; their subscriber
/// buffers hold more than 2 × [`observer_window`] samples.
#[derive(Debug, Clone)]
pub struct ObserverBatch {
    clock: Clock,
    window: u64,
    sleep_ns: u64,
    last_tick: Option<u64>,
}

impl ObserverBatch {
    const MIN_SLEEP_NS: u64 = 50_000;
    const MAX_SLEEP_NS: u64 = 2_000_000;
    /// Real time: the sleep after each batch.
    pub const REAL_TIME_SLEEP_NS: u64 = 10_000_000;

    pub fn new(clock: Clock) -> ObserverBatch {
        ObserverBatch {
            clock,
            window: observer_window(),
            sleep_ns: match clock {
                Clock::Lockstep => 200_000,
                _ => Self::REAL_TIME_SLEEP_NS,
            },
            last_tick: None,
        }
    }

    /// Call after a batch is drained and acknowledged up to `tick`: adapts the sleep to the
    /// ticks this batch held (lockstep), then sleeps.
    pub fn after(&mut self, tick: u64) {
        if self.clock != Clock::Lockstep {
            pacing::sleep_until(pacing::now_ns() + self.sleep_ns);
            return;
        }
        // ticks per batch aimed at: half the window, so the plant is never held up
        let target = self.window / 2;
        let n = self
            .last_tick
            .map(|l| tick.saturating_sub(l))
            .unwrap_or(target);
        self.last_tick = Some(tick);
        self.sleep_ns = if n >= self.window * 3 / 4 {
            // the plant was at (or near) the end of its window: it may have waited for us
            self.sleep_ns / 2
        } else if n > 0 {
            // aim at the target, by at most a factor of 2 per batch
            let want = self.sleep_ns as f64 * target as f64 / n as f64;
            want.clamp(self.sleep_ns as f64 / 2.0, self.sleep_ns as f64 * 2.0) as u64
        } else {
            self.sleep_ns
        }
        .clamp(Self::MIN_SLEEP_NS, Self::MAX_SLEEP_NS);
        pacing::sleep_until(pacing::now_ns() + self.sleep_ns);
    }
}
