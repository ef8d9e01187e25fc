//! Doorbells: one futex word per topic, in a small shared-memory file of the pipeline
//! (`/dev/shm/<prefix>quad_bells_v<LAYOUT_VERSION>`), the control chain's wake-up (lockstep and
//! real time; observers still wake in the WaitSet).
//!
//! The samples still travel over iceoryx2, and every publisher still notifies the topic's
//! iceoryx2 event (observers and the fallback path wait on those in a WaitSet). A doorbell is
//! only the cheaper way for a stage of the control chain to sleep until one of its inputs has a sample:
//! iceoryx2's event is a unix datagram per notification, read back by `recvfrom` after an
//! `epoll_wait` on the listener's socket; the doorbell is an atomic counter and, only when a
//! consumer sleeps on it, one `futex` wake (`flightctl bench` measures a hop both ways: its
//! WaitSet and futex rows).
//!
//! Protocol (no lost wake-ups): a publisher sends the sample, then increments the topic's
//! `seq` and wakes the futex if `waiters > 0`. A consumer reads the `seq` of its inputs
//! ([`Bells::snapshot`]) *before* it drains them, and when it has nothing left to do registers
//! in `waiters` and sleeps while every `seq` still has the value it read (`futex_waitv`, several
//! topics at once). A sample sent before the snapshot was drained after it; one sent after it
//! changed a `seq`, so the kernel returns at once, or — if the consumer already sleeps — the
//! publisher, whose read of `waiters` follows its increment (all sequentially consistent), sees
//! the registration and wakes it. No subscriber is polled for the decision to sleep.
//!
//! A stale file (a crashed run) is harmless: the counters only need to change, and a `waiters`
//! left high by a killed consumer costs its publishers a needless wake-up call. The launcher's
//! sweep of the pipeline's files removes it.

use anyhow::{anyhow, Result};
use std::sync::atomic::{
    AtomicU32,
    Ordering::{Relaxed, SeqCst},
};

/// One topic's doorbell, on a cache line of its own.
#[repr(C, align(64))]
pub struct Bell {
    seq: AtomicU32,
    waiters: AtomicU32,
}

/// The slot after the topics' doorbells: a control word, not a bell (its `seq` holds the
/// lockstep hand-over, [`Bells::handover`]).
const CONTROL: usize = ipc_types::TOPICS.len();

/// Due-tick doorbells, after the control word: `(input, output)` rings a bell of its own when a
/// sample of `input` is sent for a tick on which `output` is due, beside `input`'s own bell. A
/// stage that steps on every sample of `input` but publishes `output` only on its due ticks
/// sleeps on it in lockstep ([`crate::OnDueTicks`]) and steps the samples it queued meanwhile
/// in one turn: heightflow, on the attitude estimate, one turn in five ticks instead of five.
pub static DUE: [(&ipc_types::TopicSpec, &ipc_types::TopicSpec); 1] =
    [(&ipc_types::ATTITUDE, &ipc_types::HEIGHT)];

/// The doorbell index of `DUE[i]`.
pub fn due_slot(i: usize) -> usize {
    CONTROL + 1 + i
}

/// The due-tick bell a publisher of `topic` also rings, and the output whose due ticks it
/// rings on (at most one per input topic).
pub fn due_of(topic: usize) -> Option<(usize, &'static ipc_types::TopicSpec)> {
    DUE.iter()
        .position(|(input, _)| ipc_types::topic_index(input) == topic)
        .map(|i| (due_slot(i), DUE[i].1))
}

/// The due-tick bell of an input topic and an output: `DUE`'s slot, if there is one.
pub fn due_bell(input: &ipc_types::TopicSpec, output: &ipc_types::TopicSpec) -> Option<usize> {
    due_of(ipc_types::topic_index(input))
        .filter(|(_, o)| o.name == output.name)
        .map(|(slot, _)| slot)
}

/// The mapped doorbells of a pipeline, indexed like `ipc_types::TOPICS`, and a control word.
pub struct Bells {
    base: *const Bell,
    len: usize,
}

// the mapping is shared memory of atomics, valid for the life of the process
unsafe impl Send for Bells {}
unsafe impl Sync for Bells {}

impl Drop for Bells {
    fn drop(&mut self) {
        unsafe {
            libc::munmap(
                self.base as *mut libc::c_void,
                self.len * std::mem::size_of::<Bell>(),
            );
        }
    }
}

/// How a wait ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rung {
    /// An input had a sample, or a bell rang (the caller checks its inputs).
    Ready,
    /// Nothing came within the timeout.
    Timeout,
    /// A signal interrupted the wait.
    Interrupted,
}

/// The file of a pipeline's doorbells.
pub fn path(pipeline: &str) -> std::path::PathBuf {
    std::path::PathBuf::from(format!(
        "/dev/shm/{}quad_bells_v{}",
        crate::prefix_of(pipeline),
        ipc_types::LAYOUT_VERSION
    ))
}

impl Bells {
    /// Opens (creating if needed) the doorbells of a pipeline. Fails on a kernel without
    /// `futex_waitv` (Linux < 5.16): the caller then waits in the WaitSet.
    pub fn open(pipeline: &str) -> Result<Bells> {
        use std::os::unix::fs::OpenOptionsExt;
        use std::os::unix::io::AsRawFd;
        if !waitv_supported() {
            anyhow::bail!("futex_waitv is not supported by this kernel");
        }
        let len = ipc_types::TOPICS.len() + 1 + DUE.len();
        let bytes = len * std::mem::size_of::<Bell>();
        let p = path(pipeline);
        let f = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .mode(0o600)
            .open(&p)
            .map_err(|e| anyhow!("cannot open {}: {e}", p.display()))?;
        // growing is idempotent (zero-filled), and two creators agree on the size
        if f.metadata()?.len() < bytes as u64 {
            f.set_len(bytes as u64)?;
        }
        let base = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                bytes,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                f.as_raw_fd(),
                0,
            )
        };
        if base == libc::MAP_FAILED {
            anyhow::bail!(
                "cannot map {}: {}",
                p.display(),
                std::io::Error::last_os_error()
            );
        }
        Ok(Bells {
            base: base as *const Bell,
            len,
        })
    }

    /// The lockstep hand-over on a shared CPU, as the plant measured it ([`crate::handover`];
    /// sleep until it writes one).
    pub fn handover(&self) -> crate::handover::Handover {
        crate::handover::Handover::from_word(self.bell(CONTROL).seq.load(Relaxed))
    }

    /// Sets the hand-over every stage follows from its next wait on.
    pub fn set_handover(&self, h: crate::handover::Handover) {
        self.bell(CONTROL).seq.store(h.word(), Relaxed);
    }

    fn bell(&self, topic: usize) -> &Bell {
        assert!(topic < self.len);
        unsafe { &*self.base.add(topic) }
    }

    /// After a sample of `topic` was sent: rings its bell (a system call only when a consumer
    /// sleeps on it).
    pub fn ring(&self, topic: usize) {
        let b = self.bell(topic);
        b.seq.fetch_add(1, SeqCst);
        if b.waiters.load(SeqCst) > 0 {
            unsafe {
                libc::syscall(
                    libc::SYS_futex,
                    b.seq.as_ptr(),
                    libc::FUTEX_WAKE,
                    i32::MAX,
                    0usize,
                    0usize,
                    0u32,
                );
            }
        }
    }

    /// How often `topic`'s bell has rung (wrapping).
    pub fn count(&self, topic: usize) -> u32 {
        self.bell(topic).seq.load(SeqCst)
    }

    /// The bells' counts now: taken before the inputs are drained, for [`Bells::wait_since`].
    pub fn snapshot(&self, topics: &[usize]) -> Snapshot {
        let mut s = Snapshot::default();
        for (v, &t) in s.0.iter_mut().zip(topics) {
            *v = self.bell(t).seq.load(SeqCst);
        }
        s
    }

    /// Sleeps until a bell of `topics` rings after `since` was taken (at once if one rang
    /// since), a signal arrives, or `timeout_ns` passes. A sample sent before `since` was taken
    /// must have been read since (the caller drains its inputs after the snapshot): then no
    /// sample can wait unseen while this sleeps.
    pub fn wait_since(&self, topics: &[usize], since: &Snapshot, timeout_ns: u64) -> Rung {
        let mut waiters = [FutexWaitv::default(); MAX_WAIT];
        let n = topics.len().min(MAX_WAIT);
        for ((w, &t), &v) in waiters.iter_mut().zip(&topics[..n]).zip(&since.0) {
            let b = self.bell(t);
            // registered before the kernel compares the count: a ring after that wakes us
            b.waiters.fetch_add(1, SeqCst);
            w.uaddr = b.seq.as_ptr() as u64;
            w.val = v as u64;
            w.flags = FUTEX2_SIZE_U32;
        }
        let deadline = crate::pacing::now_ns().saturating_add(timeout_ns);
        let ts = libc::timespec {
            tv_sec: (deadline / 1_000_000_000) as libc::time_t,
            tv_nsec: (deadline % 1_000_000_000) as libc::c_long,
        };
        let rc = unsafe {
            libc::syscall(
                SYS_FUTEX_WAITV,
                waiters.as_ptr(),
                n as u32,
                0u32,
                &ts as *const libc::timespec,
                libc::CLOCK_MONOTONIC,
            )
        };
        let r = if rc >= 0 {
            Rung::Ready
        } else {
            match std::io::Error::last_os_error().raw_os_error() {
                Some(libc::ETIMEDOUT) => Rung::Timeout,
                Some(libc::EINTR) => Rung::Interrupted,
                // EAGAIN: a bell rang since the snapshot
                _ => Rung::Ready,
            }
        };
        for &t in &topics[..n] {
            self.bell(t).waiters.fetch_sub(1, SeqCst);
        }
        r
    }
}

/// Bell counts of a wait set ([`Bells::snapshot`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Snapshot([u32; MAX_WAIT]);

/// Inputs a stage can sleep on at once (futex_waitv allows 128).
pub const MAX_WAIT: usize = 8;

const SYS_FUTEX_WAITV: libc::c_long = libc::SYS_futex_waitv;
const FUTEX2_SIZE_U32: u32 = 0x02;

#[repr(C)]
#[derive(Clone, Copy, Default)]
struct FutexWaitv {
    val: u64,
    uaddr: u64,
    flags: u32,
    reserved: u32,
}

/// Whether the kernel has `futex_waitv` (a zero-length call fails with EINVAL, not ENOSYS).
fn waitv_supported() -> bool {
    let rc = unsafe {
        libc::syscall(
            SYS_FUTEX_WAITV,
            std::ptr::null::<FutexWaitv>(),
            0u32,
            0u32,
            std::ptr::null::<libc::timespec>(),
            libc::CLOCK_MONOTONIC,
        )
    };
    !(rc < 0 && std::io::Error::last_os_error().raw_os_error() == Some(libc::ENOSYS))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bells(name: &str) -> Bells {
        let _ = std::fs::remove_file(path(name));
        Bells::open(name).unwrap()
    }

    #[test]
    fn a_ring_wakes_a_sleeper_on_another_thread() {
        let name = format!("belltest-{}", std::process::id());
        let b = std::sync::Arc::new(bells(&name));
        let b2 = b.clone();
        let since = b.snapshot(&[3, 5]);
        let h = std::thread::spawn(move || b2.wait_since(&[3, 5], &since, 10_000_000_000));
        std::thread::sleep(std::time::Duration::from_millis(50));
        b.ring(5);
        // woken by the ring, not by the 10 s timeout
        assert_eq!(h.join().unwrap(), Rung::Ready);
        assert_eq!(b.bell(5).waiters.load(SeqCst), 0);
        let _ = std::fs::remove_file(path(&name));
    }

    #[test]
    fn rings_since_the_snapshot_and_timeouts_do_not_sleep_forever() {
        let name = format!("belltest2-{}", std::process::id());
        let b = bells(&name);
        // a ring after the snapshot: no sleep at all
        let since = b.snapshot(&[0]);
        b.ring(0);
        assert_eq!(b.wait_since(&[0], &since, 10_000_000_000), Rung::Ready);
        let since = b.snapshot(&[0, 1]);
        assert_eq!(b.wait_since(&[0, 1], &since, 2_000_000), Rung::Timeout);
        assert_eq!(b.bell(0).waiters.load(SeqCst), 0);
        // a second opener sees the same words
        let c = Bells::open(&name).unwrap();
        b.ring(2);
        assert_eq!(c.bell(2).seq.load(SeqCst), 1);
        let _ = std::fs::remove_file(path(&name));
    }
}
