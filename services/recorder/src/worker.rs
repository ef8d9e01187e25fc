//! A thread of its own behind a bounded queue, for the recorder's writers (MCAP, Rerun columns):
//! the main thread only drains, hands work over and acknowledges; a writer that falls behind
//! fills the queue and so holds the main thread (and through the acknowledgements the plant)
//! back, instead of buffering without limit. Its first error ends it and comes back from the
//! next [`Worker::send`] or from [`Worker::finish`]; dropping a worker waits for it. A hand-over
//! that waits [`STARVED`] for room means the writers are starved (in lockstep they run at nice
//! 10, and CPU-bound work at nice 0 beside the pipeline can leave them almost nothing): they are
//! put back at nice 0 for the rest of the run ([`crate::writers_starved`]).

use anyhow::{anyhow, Result};
use crossbeam_channel::{Receiver, Sender};
use std::thread::JoinHandle;
use std::time::Duration;

/// How long a hand-over waits for room before the writers count as starved. In flight the
/// queues drain within milliseconds; the lockstep plant gives up on an observer that has not
/// acknowledged for 2 s.
pub const STARVED: Duration = Duration::from_millis(100);

pub struct Worker<J: Send + 'static> {
    name: &'static str,
    tx: Option<Sender<J>>,
    handle: Option<JoinHandle<Result<u64>>>,
}

impl<J: Send + 'static> Worker<J> {
    /// Starts thread `name` running `body` on the jobs; `queue` jobs may wait before
    /// [`Worker::send`] blocks. `body` returns a count for [`Worker::finish`].
    pub fn start(
        name: &'static str,
        queue: usize,
        body: impl FnOnce(Receiver<J>) -> Result<u64> + Send + 'static,
    ) -> Result<Worker<J>> {
        let (tx, rx) = crossbeam_channel::bounded::<J>(queue);
        let handle = std::thread::Builder::new()
            .name(name.into())
            .spawn(move || body(rx))?;
        Ok(Worker {
            name,
            tx: Some(tx),
            handle: Some(handle),
        })
    }

    /// Hands a job over (waits while the queue is full).
    pub fn send(&mut self, job: J) -> Result<()> {
        let name = self.name;
        let tx = self
            .tx
            .as_ref()
            .ok_or_else(|| anyhow!("{name}: already finished"))?;
        let sent = match tx.send_timeout(job, STARVED) {
            Ok(()) => Ok(()),
            Err(crossbeam_channel::SendTimeoutError::Timeout(job)) => {
                crate::writers_starved();
                tx.send(job).map_err(|_| ())
            }
            Err(crossbeam_channel::SendTimeoutError::Disconnected(_)) => Err(()),
        };
        if sent.is_err() {
            // the thread ended early: its error says why
            return Err(self
                .finish()
                .err()
                .unwrap_or_else(|| anyhow!("{name}: ended early")));
        }
        Ok(())
    }

    /// Closes the queue and waits until every job is done: the body's count, or its error.
    pub fn finish(&mut self) -> Result<u64> {
        let name = self.name;
        self.tx = None;
        match self.handle.take() {
            Some(h) => h.join().map_err(|_| anyhow!("{name}: panicked"))?,
            None => Err(anyhow!("{name}: already finished")),
        }
    }
}

impl<J: Send + 'static> Drop for Worker<J> {
    fn drop(&mut self) {
        if self.handle.is_some() {
            if let Err(e) = self.finish() {
                tracing::warn!("{e}");
            }
        }
    }
}
