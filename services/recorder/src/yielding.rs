//! Real time: the recorder yields the CPU to the control chain while it keeps up.
//!
//! In real time the chain wakes 500 times a second for a few tens of µs, and the recorder wakes
//! every 10 ms to drain a batch, then compresses and writes behind its queues. At normal
//! priority a recorder burst that holds the CPU when a stage wakes delays that tick by up to
//! the scheduler's slice (`flightctl bench`: the real-time rows with and without the
//! recorder). Under `SCHED_IDLE` every wake-up of a normal task
//! preempts the recorder at once — but a SCHED_IDLE task gets almost no CPU while normal tasks
//! are runnable, so on a busy machine it would fall behind and lose samples (with two busy loops on the
//! two CPUs it lost most of a run's samples; a rule in the main thread that watched for long
//! batches noticed only after seconds). Hence a watchdog: a thread of its
//! own under the normal policy, asleep but for a look every [`Watchdog::LOOK_NS`], which puts
//! every thread back under the normal policy for the rest of the run as soon as the main
//! thread has not come round for [`Watchdog::STALL_NS`] (it comes round at least every 50 ms,
//! every 10 ms in flight). The subscribers' buffers (512 samples, ≥ 1 s at the base rate) cover
//! that.
//!
//! Lockstep is unchanged: there the plant waits for the recorder's acknowledgements.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering::Relaxed};
use std::sync::Arc;

/// What the recorder should run under.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Policy {
    /// `SCHED_IDLE`: preempted by every wake-up of a normal task.
    Idle,
    /// `SCHED_OTHER` at nice 0.
    Normal,
}

/// Whether the main thread, last seen at `beat_ns`, has been kept away too long at `now_ns`.
pub fn stalled(now_ns: u64, beat_ns: u64) -> bool {
    now_ns.saturating_sub(beat_ns) > Watchdog::STALL_NS
}

/// Puts the recorder under SCHED_IDLE and watches that it keeps up (module docs).
pub struct Watchdog {
    beat: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
    returned: Arc<AtomicU64>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Watchdog {
    /// The main thread comes round at least every 50 ms (its wait's timeout).
    pub const STALL_NS: u64 = 150_000_000;
    pub const LOOK_NS: u64 = 25_000_000;

    /// Every thread of the process under SCHED_IDLE, and the watchdog started; `None` (nothing
    /// changed) where a thread could not come back from SCHED_IDLE.
    pub fn start() -> Option<Watchdog> {
        if !can_return() {
            return None;
        }
        let n = apply(Policy::Idle);
        tracing::debug!("recorder: {n} threads under SCHED_IDLE");
        let beat = Arc::new(AtomicU64::new(runtime::pacing::now_ns()));
        let stop = Arc::new(AtomicBool::new(false));
        let returned = Arc::new(AtomicU64::new(0));
        let (b, s, r) = (beat.clone(), stop.clone(), returned.clone());
        let thread = std::thread::Builder::new()
            .name("rt-watchdog".into())
            .spawn(move || {
                // it inherited SCHED_IDLE from the main thread
                set_thread(0, Policy::Normal);
                while !s.load(Relaxed) {
                    std::thread::sleep(std::time::Duration::from_nanos(Self::LOOK_NS));
                    let now = runtime::pacing::now_ns();
                    if stalled(now, b.load(Relaxed)) {
                        let n = apply(Policy::Normal);
                        r.store(now, Relaxed);
                        tracing::info!(
                            "recorder: kept off the CPU for over {} ms; {n} threads back to the normal policy",
                            Self::STALL_NS / 1_000_000
                        );
                        return;
                    }
                }
            })
            .ok()?;
        Some(Watchdog {
            beat,
            stop,
            returned,
            thread: Some(thread),
        })
    }

    /// The main thread came round.
    pub fn beat(&self) {
        self.beat.store(runtime::pacing::now_ns(), Relaxed);
    }

    /// Stops the watchdog; whether it had put the threads back under the normal policy.
    pub fn finish(mut self) -> bool {
        self.stop.store(true, Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        self.returned.load(Relaxed) != 0
    }
}

/// Puts thread `tid` (0: the calling one) under `policy`.
pub fn set_thread(tid: i32, policy: Policy) -> bool {
    let param = libc::sched_param { sched_priority: 0 };
    let p = match policy {
        Policy::Idle => libc::SCHED_IDLE,
        Policy::Normal => libc::SCHED_OTHER,
    };
    unsafe { libc::sched_setscheduler(tid, p, &param) == 0 }
}

/// Whether a thread of this process that went under SCHED_IDLE can come back: leaving it needs
/// `CAP_SYS_NICE` or an `RLIMIT_NICE` that allows nice 0. Tried on a thread of its own, which
/// then ends; without it the recorder must not go idle (it could not recover from falling
/// behind).
pub fn can_return() -> bool {
    probe(|| set_thread(0, Policy::Idle) && set_thread(0, Policy::Normal))
}

/// Whether a thread of this process lowered to `nice` can come back to nice 0 (the same
/// privilege as [`can_return`]); tried on a thread of its own.
pub fn can_renice_back(nice: i32) -> bool {
    probe(move || {
        let set = |n: i32| unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, n) } == 0;
        set(nice) && set(0)
    })
}

/// Runs `f` on a thread of its own (which then ends, taking any change of its own scheduling
/// with it).
fn probe(f: impl FnOnce() -> bool + Send + 'static) -> bool {
    std::thread::spawn(f).join().unwrap_or(false)
}

/// The thread ids of this process (empty if /proc cannot be read).
pub fn threads() -> Vec<i32> {
    std::fs::read_dir("/proc/self/task")
        .map(|tasks| {
            tasks
                .flatten()
                .filter_map(|t| t.file_name().to_str().and_then(|s| s.parse().ok()))
                .collect()
        })
        .unwrap_or_default()
}

/// Puts every thread of this process under `policy`; returns how many it set. Threads the
/// process starts later inherit the policy of the thread that starts them.
pub fn apply(policy: Policy) -> usize {
    threads()
        .into_iter()
        .filter(|&tid| set_thread(tid, policy))
        .count()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stalled_only_past_the_bound() {
        let b = 1_000_000_000;
        assert!(!stalled(b, b));
        assert!(!stalled(b + Watchdog::STALL_NS, b));
        assert!(stalled(b + Watchdog::STALL_NS + 1, b));
        // a beat stored after the look's clock read is not a stall
        assert!(!stalled(b, b + 5));
    }

    #[test]
    fn the_probe_tells_whether_a_thread_can_come_back() {
        // on a thread of its own: the test binary's other threads keep their policy
        let back = can_return();
        let (idle, normal) = std::thread::spawn(|| {
            let idle = set_thread(0, Policy::Idle)
                && unsafe { libc::sched_getscheduler(0) } == libc::SCHED_IDLE;
            let normal = set_thread(0, Policy::Normal)
                && unsafe { libc::sched_getscheduler(0) } == libc::SCHED_OTHER;
            (idle, normal)
        })
        .join()
        .unwrap();
        assert!(idle, "going idle needs no privilege");
        assert_eq!(normal, back);
    }
}
