//! The MCAP writer on a thread of its own. Every ~512 KiB of messages the writer finishes a
//! chunk: it compresses it and writes it to the file, ~2.4 ms each, 175 times per 125 s
//! lockstep flight (0.42 s in all). Done on the recorder's main thread, the acknowledgements
//! to the plant waited for it, and the lockstep plant was held up ~220 times (0.36 s). The main
//! thread now copies each drain's messages into one [`Batch`] and hands it over; the channel
//! is bounded, so a writer that falls behind holds the main thread (and so the plant) back
//! instead of buffering without limit.

use anyhow::{anyhow, Result};
use recording::McapOut;
use std::thread::JoinHandle;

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
    tx: Option<crossbeam_channel::Sender<Batch>>,
    handle: Option<JoinHandle<Result<u64>>>,
    /// Batches come back for reuse (no allocation per drain).
    spare: crossbeam_channel::Receiver<Batch>,
}

impl McapWorker {
    /// Batches in flight before the main thread waits.
    const QUEUE: usize = 64;

    pub fn start(mut out: McapOut) -> Result<McapWorker> {
        let (tx, rx) = crossbeam_channel::bounded::<Batch>(Self::QUEUE);
        let (spare_tx, spare) = crossbeam_channel::bounded::<Batch>(Self::QUEUE);
        let handle = std::thread::Builder::new()
            .name("mcap-writer".into())
            .spawn(move || -> Result<u64> {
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
            })?;
        Ok(McapWorker {
            tx: Some(tx),
            handle: Some(handle),
            spare,
        })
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
        let tx = self
            .tx
            .as_ref()
            .ok_or_else(|| anyhow!("mcap writer closed"))?;
        if tx.send(batch).is_err() {
            // the writer ended early: its error says why
            return Err(self
                .finish()
                .err()
                .unwrap_or_else(|| anyhow!("mcap writer ended")));
        }
        Ok(())
    }

    /// Writes what is queued, finishes the file; the number of messages written.
    pub fn finish(&mut self) -> Result<u64> {
        self.tx = None;
        match self.handle.take() {
            Some(h) => h.join().map_err(|_| anyhow!("mcap writer panicked"))?,
            None => Err(anyhow!("mcap writer already finished")),
        }
    }
}
