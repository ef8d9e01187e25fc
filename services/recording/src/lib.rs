//! MCAP files of the pipeline.
//!
//! * One channel per topic of [`ipc_types::TOPICS`], one `ros2msg` schema per message type
//!   (generated from the struct definitions), `cdr` messages: the body after the 4-byte CDR
//!   header is the struct's own bytes (every field is an 8-byte word: no padding, CDR-aligned).
//!   Standard tools (the Python `mcap` reader with `mcap-ros2-support`, Foxglove, Rerun) decode
//!   every field by name without our code.
//! * Poses also go to `/tf` as `tf2_msgs/msg/TFMessage` (truth `base_link`, estimate
//!   `base_link_est`, parent `world`), which Rerun turns into 3D transforms.
//! * Log time = sim time. Chunked (≈ 0.3 s of data per chunk), zstd, each finished chunk
//!   flushed to the file, so after kill -9 everything but the last chunk is readable.
//! * Reading ([`read_messages`]) streams records and stops with a clear error at the first
//!   corrupt or truncated record, keeping everything before it.

use anyhow::{anyhow, bail, Context, Result};
use ipc_types::*;
use std::collections::{BTreeMap, HashMap};
use std::io::{BufWriter, Write};
use std::path::Path;

mod segments;
pub use segments::*;

/// CDR little-endian encapsulation header.
pub const CDR_HEADER: [u8; 4] = [0, 1, 0, 0];
pub const TF_TOPIC: &str = "/tf";
pub const TF_SCHEMA_NAME: &str = "tf2_msgs/msg/TFMessage";

/// The standard ros2msg definition of `tf2_msgs/msg/TFMessage` with its dependencies.
pub const TF_SCHEMA: &str = "geometry_msgs/TransformStamped[] transforms
================================================================================
MSG: geometry_msgs/TransformStamped
std_msgs/Header header
string child_frame_id
geometry_msgs/Transform transform
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: geometry_msgs/Transform
geometry_msgs/Vector3 translation
geometry_msgs/Quaternion rotation
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
";

/// A minimal CDR (little-endian) writer for the standard messages we emit.
#[derive(Default)]
pub struct Cdr {
    pub buf: Vec<u8>,
}

impl Cdr {
    pub fn new() -> Cdr {
        Cdr {
            buf: CDR_HEADER.to_vec(),
        }
    }
    fn align(&mut self, n: usize) {
        while (self.buf.len() - 4) % n != 0 {
            self.buf.push(0);
        }
    }
    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }
}

/// One frame of a TF message.
pub struct Pose<'a> {
    pub child: &'a str,
    pub translation: [f64; 3],
    /// (w, x, y, z)
    pub quaternion: [f64; 4],
}

/// CDR body of a `tf2_msgs/msg/TFMessage` with `poses` relative to `world` at `time_ns`.
pub fn tf_message(time_ns: u64, poses: &[Pose]) -> Vec<u8> {
    let mut c = Cdr::new();
    c.u32(poses.len() as u32);
    for p in poses {
        c.i32((time_ns / 1_000_000_000) as i32);
        c.u32((time_ns % 1_000_000_000) as u32);
        c.string("world");
        c.string(p.child);
        for v in p.translation {
            c.f64(v);
        }
        let q = p.quaternion;
        for v in [q[1], q[2], q[3], q[0]] {
            c.f64(v);
        }
    }
    c.buf
}

/// Writes a run's MCAP file.
pub struct McapOut {
    writer: mcap::Writer<BufWriter<std::fs::File>>,
    /// Channel id per topic, indexed like [`TOPICS`].
    channels: Vec<u16>,
    /// Last log time per channel id: log times never go backwards on a channel, even when
    /// several publishers (lifecycle) interleave; the sender's stamp stays in `publish_time`.
    last_log: Vec<u64>,
    /// One message's CDR body, reused.
    buf: Vec<u8>,
    tf: u16,
    seq: u32,
    bytes_since_flush: usize,
    pub messages: u64,
}

/// Chunk size: about 0.3 s of the pipeline's data (~1.75 MB/s before compression). The writer
/// keeps one chunk-index entry (~150 B) per chunk for the file's summary until it closes: 128 KiB
/// chunks (13 per second of flight) grew the recorder 2 kB/s, 512 KiB ones 0.5 kB/s.
pub const CHUNK_BYTES: usize = 512 * 1024;

/// Largest record or uncompressed chunk [`read_messages`] accepts: a bound against corrupt size
/// fields (our chunks are ~[`CHUNK_BYTES`]).
pub const MAX_RECORD_BYTES: usize = 256 << 20;

impl McapOut {
    pub fn create(path: &Path, metadata: &[(String, BTreeMap<String, String>)]) -> Result<McapOut> {
        let file = std::fs::File::create(path)
            .with_context(|| format!("cannot create {}", path.display()))?;
        let mut writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            // zstd level 1 instead of the default 3: 12 % less recorder CPU per lockstep flight
            // (1.76 → 1.55 s, interleaved runs), the file 0.06 % bigger (our f64 fields)
            .compression_level(1)
            // (the crate's default zstd workers, one per CPU, are kept: single-threaded
            // compression takes less recorder CPU per lockstep flight, but with it the
            // 10-minute real-time soak's recorder grows in steps beyond the soak's memory
            // bound, for a cause not isolated)
            .chunk_size(Some(CHUNK_BYTES as u64))
            .profile("ros2")
            .library("quadstack-recorder")
            .create(BufWriter::new(file))
            .map_err(|e| anyhow!("mcap: {e}"))?;
        let mut channels = Vec::new();
        for t in TOPICS.iter() {
            let schema = writer
                .add_schema(t.ros_name, "ros2msg", (t.ros2msg)().as_bytes())
                .map_err(|e| anyhow!("mcap schema {}: {e}", t.ros_name))?;
            let mut meta = BTreeMap::new();
            meta.insert("type_name".to_string(), (t.type_name)().to_string());
            meta.insert("rate_hz".to_string(), format!("{}", t.rate_hz()));
            let ch = writer
                .add_channel(schema, t.name, "cdr", &meta)
                .map_err(|e| anyhow!("mcap channel: {e}"))?;
            channels.push(ch);
        }
        let tf_schema = writer
            .add_schema(TF_SCHEMA_NAME, "ros2msg", TF_SCHEMA.as_bytes())
            .map_err(|e| anyhow!("{e}"))?;
        let tf = writer
            .add_channel(tf_schema, TF_TOPIC, "cdr", &BTreeMap::new())
            .map_err(|e| anyhow!("{e}"))?;
        for (name, m) in metadata {
            writer
                .write_metadata(&mcap::records::Metadata {
                    name: name.clone(),
                    metadata: m.clone(),
                })
                .map_err(|e| anyhow!("mcap metadata: {e}"))?;
        }
        Ok(McapOut {
            writer,
            last_log: vec![0; 1 + channels.iter().copied().max().unwrap_or(0).max(tf) as usize],
            channels,
            buf: Vec::new(),
            tf,
            seq: 0,
            bytes_since_flush: 0,
            messages: 0,
        })
    }

    fn write(&mut self, channel: u16, time_ns: u64, data: &[u8]) -> Result<()> {
        self.seq = self.seq.wrapping_add(1);
        let last = &mut self.last_log[channel as usize];
        *last = (*last).max(time_ns);
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: self.seq,
            log_time: *last,
            publish_time: time_ns,
        };
        self.writer
            .write_to_known_channel(&header, data)
            .map_err(|e| anyhow!("mcap write: {e}"))?;
        self.messages += 1;
        self.bytes_since_flush += data.len() + 32;
        if self.bytes_since_flush >= CHUNK_BYTES {
            // finish the chunk and push it to the file: crash tolerance
            self.writer
                .flush()
                .map_err(|e| anyhow!("mcap flush: {e}"))?;
            self.bytes_since_flush = 0;
        }
        Ok(())
    }

    /// Writes one message of the table.
    pub fn message<T: Message>(&mut self, m: &T) -> Result<()> {
        self.message_bytes(
            ipc_types::topic_index(T::TOPIC),
            m.header().sim_time_ns,
            as_bytes(m),
        )
    }

    /// Writes the bytes of one message of topic `TOPICS[topic]` (as [`as_bytes`] gives them).
    pub fn message_bytes(&mut self, topic: usize, time_ns: u64, payload: &[u8]) -> Result<()> {
        let ch = *self
            .channels
            .get(topic)
            .ok_or_else(|| anyhow!("mcap: no topic #{topic}"))?;
        let mut data = std::mem::take(&mut self.buf);
        data.clear();
        data.extend_from_slice(&CDR_HEADER);
        data.extend_from_slice(payload);
        let r = self.write(ch, time_ns, &data);
        self.buf = data;
        r
    }

    /// Writes a TF message.
    pub fn tf(&mut self, time_ns: u64, poses: &[Pose]) -> Result<()> {
        self.tf_bytes(time_ns, &tf_message(time_ns, poses))
    }

    /// Writes a TF message encoded by [`tf_message`].
    pub fn tf_bytes(&mut self, time_ns: u64, data: &[u8]) -> Result<()> {
        let ch = self.tf;
        self.write(ch, time_ns, data)
    }

    pub fn finish(mut self) -> Result<()> {
        self.writer
            .finish()
            .map_err(|e| anyhow!("mcap finish: {e}"))?;
        let mut w = self.writer.into_inner();
        w.flush()?;
        Ok(())
    }
}

pub use ipc_types::as_bytes;

/// Decodes a CDR body written by [`McapOut::message`]; errors name the topic and the problem.
pub fn decode<T: Message>(data: &[u8]) -> Result<T> {
    let want = 4 + std::mem::size_of::<T>();
    if data.len() != want {
        bail!(
            "{}: message of {} bytes, expected {want} for {}",
            T::TOPIC.name,
            data.len(),
            T::versioned_name()
        );
    }
    if data[..4] != CDR_HEADER {
        bail!(
            "{}: not a little-endian CDR body (header {:02x?})",
            T::TOPIC.name,
            &data[..4]
        );
    }
    let mut m = T::default();
    // SAFETY: T is plain data of exactly this many bytes (see `as_bytes`); every bit pattern of
    // u64/i64/f64 words is a valid value.
    unsafe {
        std::ptr::copy_nonoverlapping(
            data[4..].as_ptr(),
            (&mut m as *mut T) as *mut u8,
            std::mem::size_of::<T>(),
        );
    }
    Ok(m)
}

/// A message read back from a file.
#[derive(Debug, Clone)]
pub struct Recorded {
    pub topic: String,
    pub log_time: u64,
    pub data: Vec<u8>,
}

/// What [`read_messages`] found.
#[derive(Debug, Default)]
pub struct ReadResult {
    pub messages: Vec<Recorded>,
    /// Set when the file ended early or a record was corrupt: what went wrong and where.
    pub error: Option<String>,
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    /// Where each segment's messages start ([`read_run`]; one file: `[0]`).
    pub segment_starts: Vec<usize>,
}

/// The decoded messages of `T`'s topic, in recorded order.
pub fn topic<T: Message>(msgs: &[Recorded]) -> Result<Vec<T>> {
    msgs.iter()
        .filter(|m| m.topic == T::TOPIC.name)
        .map(|m| decode::<T>(&m.data))
        .collect()
}

/// Reads every message of an MCAP file in file order. A truncated or corrupt file gives the
/// messages before the damage and the error in [`ReadResult::error`]; a file that is not MCAP at
/// all is an error.
pub fn read_messages(path: &Path) -> Result<ReadResult> {
    let mut out = ReadResult::default();
    let mut messages = Vec::new();
    let (metadata, error) = visit_messages(path, |topic, log_time, data| {
        messages.push(Recorded {
            topic: topic.to_string(),
            log_time,
            data: data.to_vec(),
        })
    })?;
    out.messages = messages;
    out.metadata = metadata;
    out.error = error;
    out.segment_starts = vec![0];
    Ok(out)
}

/// Metadata records of a file, as (name, key → value).
pub type Metadata = Vec<(String, BTreeMap<String, String>)>;

/// Streams the messages of an MCAP file in file order to `each(topic, log_time, data)` without
/// holding them: returns the file's metadata and, for a truncated or corrupt file, what went
/// wrong (the messages before the damage were visited). A file that is not MCAP is an error.
pub fn visit_messages(
    path: &Path,
    mut each: impl FnMut(&str, u64, &[u8]),
) -> Result<(Metadata, Option<String>)> {
    let buf = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    if buf.len() < 8 || &buf[..8] != mcap::MAGIC {
        bail!("{} is not an MCAP file (bad magic)", path.display());
    }
    let mut metadata = Vec::new();
    let mut channels: HashMap<u16, String> = HashMap::new();
    let mut count = 0usize;
    use mcap::records::Record;
    // the sans-io reader with a bound on every record and chunk: a corrupt length field is an
    // error, not a huge allocation (mcap's ChunkReader has no such bound); chunks are unpacked
    // by the reader itself (their CRCs checked)
    use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_record_length_limit(MAX_RECORD_BYTES)
            .with_validate_chunk_crcs(true),
    );
    let mut rest: &[u8] = &buf;
    while let Some(event) = reader.next_event() {
        let record = match event {
            Ok(LinearReadEvent::ReadRequest(need)) => {
                let n = need.min(rest.len());
                reader.insert(n).copy_from_slice(&rest[..n]);
                reader.notify_read(n);
                rest = &rest[n..];
                continue;
            }
            Ok(LinearReadEvent::Record { data, opcode }) => mcap::parse_record(opcode, data),
            Err(e) => Err(e),
        };
        // channels and messages, whether at the top level or inside a chunk
        match record {
            Ok(Record::Channel(c)) => {
                channels.insert(c.id, c.topic.to_string());
            }
            Ok(Record::Message { header, data }) => {
                let topic = channels
                    .get(&header.channel_id)
                    .map(String::as_str)
                    .unwrap_or_default();
                each(topic, header.log_time, &data);
                count += 1;
            }
            Ok(Record::Metadata(m)) => metadata.push((m.name.clone(), m.metadata.clone())),
            Ok(_) => {}
            Err(e) => {
                let error = format!("{} after {count} messages: {e}", path.display());
                return Ok((metadata, Some(error)));
            }
        }
    }
    Ok((metadata, None))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_truncation() {
        let dir = std::env::temp_dir().join(format!("rec-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("a.mcap");
        let mut out = McapOut::create(
            &path,
            &[("run".into(), BTreeMap::from([("seed".into(), "3".into())]))],
        )
        .unwrap();
        for k in 0..3000u64 {
            let mut m = RawImu {
                header: Header::at(k),
                ..Default::default()
            };
            m.gyro_dps = [k as f64, 1.0, 2.0];
            out.message(&m).unwrap();
            out.tf(
                tick_time_ns(k),
                &[Pose {
                    child: "base_link",
                    translation: [0.0; 3],
                    quaternion: [1.0, 0.0, 0.0, 0.0],
                }],
            )
            .unwrap();
        }
        out.finish().unwrap();
        let r = read_messages(&path).unwrap();
        assert!(r.error.is_none(), "{:?}", r.error);
        let imu: Vec<RawImu> = r
            .messages
            .iter()
            .filter(|m| m.topic == "quad/raw_imu")
            .map(|m| decode::<RawImu>(&m.data).unwrap())
            .collect();
        assert_eq!(imu.len(), 3000);
        assert_eq!(imu[1234].gyro_dps[0], 1234.0);
        assert_eq!(r.metadata[0].1["seed"], "3");
        // truncated file: everything before the cut, and a clear error
        let bytes = std::fs::read(&path).unwrap();
        let cut = dir.join("cut.mcap");
        std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
        let r = read_messages(&cut).unwrap();
        assert!(r.error.is_some());
        let n = r
            .messages
            .iter()
            .filter(|m| m.topic == "quad/raw_imu")
            .count();
        assert!(n > 1000 && n < 3000, "{n}");
        // not an MCAP file
        std::fs::write(&cut, b"hello world, not mcap").unwrap();
        assert!(read_messages(&cut)
            .unwrap_err()
            .to_string()
            .contains("not an MCAP file"));
        // wrong size for the type
        assert!(decode::<Truth>(&r.messages[0].data).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn tf_cdr_layout() {
        let b = tf_message(
            1_500_000_000,
            &[Pose {
                child: "a",
                translation: [1.0, 2.0, 3.0],
                quaternion: [1.0, 0.0, 0.0, 0.0],
            }],
        );
        assert_eq!(&b[..4], &CDR_HEADER);
        assert_eq!(u32::from_le_bytes(b[4..8].try_into().unwrap()), 1); // sequence length
        assert_eq!(i32::from_le_bytes(b[8..12].try_into().unwrap()), 1); // sec
        assert_eq!(
            u32::from_le_bytes(b[12..16].try_into().unwrap()),
            500_000_000
        );
    }
}
