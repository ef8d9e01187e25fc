//! The segments of a recorded run. The recorder writes `run.mcap` and `run.rrd`; a recorder
//! that the supervisor restarted after it died writes the next segment, `run.1.mcap` and
//! `run.1.rrd`, then `run.2.…`, each file readable on its own. [`read_run`] reads a run's
//! segments as one recording; [`Coverage`] says what they hold: each segment's ticks, the gaps
//! between segments, and the samples that no segment holds.

use super::{visit_messages, ReadResult, Recorded};
use anyhow::{bail, Result};
use ipc_types::*;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// The file of segment `n` of a run in `dir`: `base.ext` for the first, `base.n.ext` after it.
pub fn segment_file(dir: &Path, base: &str, n: usize, ext: &str) -> PathBuf {
    if n == 0 {
        dir.join(format!("{base}.{ext}"))
    } else {
        dir.join(format!("{base}.{n}.{ext}"))
    }
}

/// The segment number of a file named `run.mcap` (0) or `run.N.mcap` (N).
fn segment_number(name: &str) -> Option<usize> {
    let middle = name.strip_prefix("run.")?.strip_suffix("mcap")?;
    match middle {
        "" => Some(0),
        m => m.strip_suffix('.')?.parse().ok().filter(|n| *n > 0),
    }
}

/// The MCAP segments, in order, of the run that `path` names: a run folder, or one of its
/// `run.mcap` / `run.N.mcap` files. Any other file is a run of one segment.
pub fn segments(path: &Path) -> Vec<PathBuf> {
    let dir = if path.is_dir() {
        path.to_path_buf()
    } else {
        let named = path
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(segment_number);
        match (named, path.parent()) {
            (Some(_), Some(parent)) => parent.to_path_buf(),
            _ => return vec![path.to_path_buf()],
        }
    };
    let mut found: Vec<(usize, PathBuf)> = std::fs::read_dir(&dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let n = segment_number(e.file_name().to_str()?)?;
            Some((n, e.path()))
        })
        .collect();
    found.sort();
    found.into_iter().map(|(_, p)| p).collect()
}

/// Reads every segment of the run that `path` names ([`segments`]) as one recording, in order:
/// the messages of all of them, the metadata of the first, where each segment starts in
/// [`ReadResult::segment_starts`]. A damaged segment's error is kept (the first one's) and
/// reading goes on with the next segment.
pub fn read_run(path: &Path) -> Result<ReadResult> {
    let files = segments(path);
    if files.is_empty() {
        bail!("no recording in {} (no run.mcap)", path.display());
    }
    let mut out = ReadResult::default();
    for (i, f) in files.iter().enumerate() {
        out.segment_starts.push(out.messages.len());
        let messages = &mut out.messages;
        let (metadata, error) = visit_messages(f, |topic, log_time, data| {
            messages.push(Recorded {
                topic: topic.to_string(),
                log_time,
                data: data.to_vec(),
            })
        })?;
        if i == 0 {
            out.metadata = metadata;
        }
        if out.error.is_none() {
            out.error = error;
        }
    }
    Ok(out)
}

/// One segment of a run: its file, how many messages it holds, the first and last truth tick
/// in it, and what went wrong reading it (a recorder killed mid-write leaves its last chunk
/// unfinished).
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Segment {
    pub file: String,
    pub messages: u64,
    pub first_tick: Option<u64>,
    pub last_tick: Option<u64>,
    pub damaged: Option<String>,
}

/// What the segments of a run hold, against what was published: every publisher numbers its
/// samples from 1 (its header's `seq`, per `instance_id`), so the samples of a publisher that no
/// segment holds are its highest number recorded less the distinct numbers recorded. The
/// lifecycle topic is left out: its publishers (every process) may announce their start before
/// a recorder subscribes.
#[derive(Debug, Clone, Default)]
pub struct Coverage {
    pub segments: Vec<Segment>,
    /// Samples no segment holds, per topic (only topics that lost some).
    pub unrecorded: BTreeMap<String, u64>,
}

/// The numbers one segment holds of one publisher: first, last and how many (in order).
#[derive(Debug, Clone, Copy)]
struct Span {
    first: u64,
    last: u64,
    count: u64,
}

impl Coverage {
    /// Reads the segments of the run that `path` names ([`segments`]), one at a time.
    pub fn of_run(path: &Path) -> Result<Coverage> {
        let files = segments(path);
        if files.is_empty() {
            bail!("no recording in {} (no run.mcap)", path.display());
        }
        let topics: HashMap<&str, usize> = TOPICS
            .iter()
            .enumerate()
            .filter(|(_, t)| t.name != STAGE_STATUS.name)
            .map(|(i, t)| (t.name, i))
            .collect();
        // (topic, publisher) → its span in each segment
        let mut spans: HashMap<(usize, u64), Vec<Span>> = HashMap::new();
        let mut out = Coverage::default();
        for f in &files {
            let mut seg = Segment {
                file: f
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default(),
                ..Default::default()
            };
            let mut here: HashMap<(usize, u64), Span> = HashMap::new();
            let (_, error) = visit_messages(f, |topic, _, data| {
                seg.messages += 1;
                let Some(&t) = topics.get(topic) else {
                    return; // /tf, and the lifecycle
                };
                // every message starts with its header: tick, sim time, instance, seq
                let word = |i: usize| {
                    data.get(4 + 8 * i..12 + 8 * i)
                        .map(|b| u64::from_le_bytes(b.try_into().unwrap()))
                };
                let (Some(tick), Some(instance), Some(seq)) = (word(0), word(2), word(3)) else {
                    return;
                };
                if topic == TRUTH.name {
                    seg.first_tick.get_or_insert(tick);
                    seg.last_tick = Some(seg.last_tick.map_or(tick, |l| l.max(tick)));
                }
                here.entry((t, instance))
                    .and_modify(|s| {
                        s.first = s.first.min(seq);
                        s.last = s.last.max(seq);
                        s.count += 1;
                    })
                    .or_insert(Span {
                        first: seq,
                        last: seq,
                        count: 1,
                    });
            })?;
            seg.damaged = error;
            for (k, s) in here {
                spans.entry(k).or_default().push(s);
            }
            out.segments.push(seg);
        }
        for ((t, _), mut s) in spans {
            s.sort_by_key(|s| s.first);
            // distinct numbers: a segment may start with samples the one before holds too
            // (a publisher's history handed to a new subscriber)
            let mut held = 0u64;
            let mut covered_to = 0u64;
            for span in &s {
                let overlap = covered_to.saturating_sub(span.first.saturating_sub(1));
                held += span.count.saturating_sub(overlap);
                covered_to = covered_to.max(span.last);
            }
            let lost = covered_to.saturating_sub(held);
            if lost > 0 {
                *out.unrecorded
                    .entry(TOPICS[t].name.to_string())
                    .or_default() += lost;
            }
        }
        Ok(out)
    }

    /// Samples that no segment holds, over every topic.
    pub fn unrecorded_total(&self) -> u64 {
        self.unrecorded.values().sum()
    }

    /// The gaps between consecutive segments: (last truth tick of one, first of the next).
    pub fn gaps(&self) -> Vec<(u64, u64)> {
        self.segments
            .windows(2)
            .filter_map(|w| Some((w[0].last_tick?, w[1].first_tick?)))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::McapOut;

    #[test]
    fn segment_files_are_numbered_after_the_first() {
        let d = Path::new("/r");
        assert_eq!(segment_file(d, "run", 0, "mcap"), Path::new("/r/run.mcap"));
        assert_eq!(segment_file(d, "run", 2, "rrd"), Path::new("/r/run.2.rrd"));
        assert_eq!(segment_number("run.mcap"), Some(0));
        assert_eq!(segment_number("run.12.mcap"), Some(12));
        for other in [
            "run.0.mcap",
            "run.x.mcap",
            "run.rrd",
            "other.mcap",
            "run.1.mcap.bak",
        ] {
            assert_eq!(segment_number(other), None, "{other}");
        }
    }

    /// Every message begins with the header the coverage reads: tick, sim time, instance, seq.
    #[test]
    fn every_message_starts_with_its_header() {
        for t in TOPICS.iter() {
            let names: Vec<String> = (t.flat_fields)().into_iter().map(|f| f.0).take(4).collect();
            assert_eq!(
                names,
                [
                    "header.tick",
                    "header.sim_time_ns",
                    "header.instance_id",
                    "header.seq"
                ],
                "{}",
                t.name
            );
        }
    }

    /// Two segments with a gap between them, the second starting with a sample the first
    /// holds too: the run reads as one, and the coverage counts what neither holds.
    #[test]
    fn a_run_of_two_segments_reads_as_one_and_counts_its_gap() {
        let dir = std::env::temp_dir().join(format!("segments-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let write = |n: usize, ticks: std::ops::Range<u64>| {
            let mut out = McapOut::create(&segment_file(&dir, "run", n, "mcap"), &[]).unwrap();
            for k in ticks {
                let mut t = Truth {
                    header: Header::at(k),
                    ..Default::default()
                };
                t.header.instance_id = 7;
                t.header.seq = k + 1;
                out.message(&t).unwrap();
            }
            out.finish().unwrap();
        };
        // ticks 0..100, then (after a gap: 100..149) 149..200, then 199..250: tick 199 is in
        // two segments
        write(0, 0..100);
        write(1, 149..200);
        write(2, 199..250);
        std::fs::write(dir.join("run.txt"), "not a segment").unwrap();
        assert_eq!(segments(&dir).len(), 3);
        assert_eq!(segments(&dir.join("run.1.mcap")).len(), 3);
        let run = read_run(&dir.join("run.mcap")).unwrap();
        assert_eq!(run.segment_starts, vec![0, 100, 151]);
        assert_eq!(run.messages.len(), 202);
        let c = Coverage::of_run(&dir).unwrap();
        assert_eq!(c.segments.len(), 3);
        assert_eq!(c.gaps(), vec![(99, 149), (199, 199)]);
        assert_eq!(
            c.unrecorded[TRUTH.name], 49,
            "ticks 100..149 are in no segment"
        );
        assert_eq!(c.unrecorded_total(), 49);
        // a file of its own is a run of one
        let lone = dir.join("copy.mcap");
        std::fs::copy(dir.join("run.mcap"), &lone).unwrap();
        assert_eq!(segments(&lone), vec![lone.clone()]);
        std::fs::remove_dir_all(&dir).ok();
    }
}
