//! The MCAP writer on a thread of its own. Every ~512 KiB of messages the writer finishes a
//! chunk: it compresses it and writes it to the file, ~2.4 ms each, 175 times per 125 s
//! lockstep flight (0.42 s in all). Done on the recorder's main thread, the acknowledgements
//! to the plant waited for it, and the lockstep plant was held up ~220 times (0.36 s). The main
//! thread now copies each drain's messages into one [`Batch`] and hands it to a [`Worker`].

use crate::worker::Worker;
use anyhow::Result;
use recording::McapOut;

/// What one entry of a batch is.
#[derive(Debug, Clone, Copy)]
enum Kind {
    /// A message of `TOPICS[i]`.
    Topic(usize),
    /// A TF message (encoded by `recording::tf_message`).
    Tf,
}

/// The messages of one drain: their bytes back to back, and where each one is.
#[derive(Default)]
pub struct Batch {
    data: Vec<u8>,
    items: Vec<(Kind, u64, usize, usize)>,
}

impl Batch {
    pub fn message(&mut self, topic: usize, time_ns: u64, payload: &[u8]) {
        self.push(Kind::Topic(topic), time_ns, payload);
    }
    pub fn tf(&mut self, time_ns: u64, data: &[u8]) {
        self.push(Kind::Tf, time_ns, data);
    }
    fn push(&mut self, kind: Kind, time_ns: u64, bytes: &[u8]) {
        let start = self.data.len();
        self.data.extend_from_slice(bytes);
        self.items.push((kind, time_ns, start, self.data.len()));
    }
    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }
}

pub struct McapWorker {
    worker: Worker<Batch>,
    /// Batches come back for reuse (no allocation per drain).
    spare: crossbeam_channel::Receiver<Batch>,
}

impl McapWorker {
    /// Batches in flight before the main thread waits: a chunk's 2.4 ms is ~2 batches in lockstep
    /// at 40× (~30 ticks a drain). Also what a kill -9 can lose beyond the unfinished chunk, so
    /// it is kept small.
    const QUEUE: usize = 8;

    pub fn start(mut out: McapOut) -> Result<McapWorker> {
        let (spare_tx, spare) = crossbeam_channel::bounded::<Batch>(Self::QUEUE);
        let worker = Worker::start(
            "mcap-writer",
            Self::QUEUE,
            move |rx: crossbeam_channel::Receiver<Batch>| {
                for mut batch in rx {
                    for &(kind, time_ns, a, b) in &batch.items {
                        let bytes = &batch.data[a..b];
                        match kind {
                            Kind::Topic(i) => out.message_bytes(i, time_ns, bytes)?,
                            Kind::Tf => out.tf_bytes(time_ns, bytes)?,
                        }
                    }
                    batch.data.clear();
                    batch.items.clear();
                    let _ = spare_tx.try_send(batch);
                }
                let n = out.messages;
                out.finish()?;
                Ok(n)
            },
        )?;
        Ok(McapWorker { worker, spare })
    }

    /// An empty batch to fill.
    pub fn batch(&self) -> Batch {
        self.spare.try_recv().unwrap_or_default()
    }

    /// Hands a batch to the writer (waits while [`Self::QUEUE`] are in flight).
    pub fn send(&mut self, batch: Batch) -> Result<()> {
        if batch.is_empty() {
            return Ok(());
        }
        self.worker.send(batch)
    }

    /// Writes what is queued, finishes the file; the number of messages written.
    pub fn finish(&mut self) -> Result<u64> {
        self.worker.finish()
    }
}
