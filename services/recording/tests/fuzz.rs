//! Bounded fuzz of MCAP reading: mutations of a valid recording (truncation at every kind of
//! offset, byte flips, overwritten ranges, absurd length fields, spliced files) never panic,
//! never allocate without bound, and give either an error or the messages before the damage.
//! Seeded (ChaCha8), so a failing case is reproducible from the printed seed and case number.

use ipc_types::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use recording::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Cases per mutation kind (the whole test reads ~2,000 files).
const CASES: usize = 400;

/// A folder per test (the tests run in parallel).
fn scratch(test: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("recording-fuzz-{}-{test}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A small valid recording: several topics, a few chunks, metadata.
fn valid(dir: &Path) -> (Vec<u8>, Vec<Recorded>) {
    let path = dir.join("valid.mcap");
    let mut out = McapOut::create(
        &path,
        &[("run".into(), BTreeMap::from([("seed".into(), "7".into())]))],
    )
    .unwrap();
    for k in 0..1500u64 {
        let mut m = RawImu {
            header: Header::at(k),
            ..Default::default()
        };
        m.gyro_dps = [k as f64, -1.0, 0.5];
        out.message(&m).unwrap();
        out.message(&AttitudeEst {
            header: Header::at(k),
            euler: [0.01 * k as f64, 0.0, 0.0],
            ..Default::default()
        })
        .unwrap();
        if k % 10 == 0 {
            out.message(&Range {
                header: Header::at(k),
                distance_m: 0.5,
                status: 0,
            })
            .unwrap();
        }
    }
    out.finish().unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let r = read_messages(&path).unwrap();
    assert!(r.error.is_none());
    (bytes, r.messages)
}

/// Reads `bytes` as a file; panics are caught and reported with the case.
fn read(dir: &Path, bytes: &[u8], what: &str) -> Option<ReadResult> {
    let path = dir.join("case.mcap");
    std::fs::write(&path, bytes).unwrap();
    let r = std::panic::catch_unwind(|| read_messages(&path));
    match r {
        Ok(Ok(r)) => {
            // every message read decodes or fails cleanly (never a panic)
            for m in &r.messages {
                let _ = std::panic::catch_unwind(|| {
                    let _ = decode::<RawImu>(&m.data);
                    let _ = decode::<AttitudeEst>(&m.data);
                })
                .unwrap_or_else(|_| panic!("decode panicked on {what}"));
            }
            Some(r)
        }
        Ok(Err(e)) => {
            assert!(!e.to_string().is_empty(), "{what}: empty error");
            None
        }
        Err(_) => panic!("read_messages panicked on {what}"),
    }
}

fn same(a: &Recorded, b: &Recorded) -> bool {
    a.topic == b.topic && a.log_time == b.log_time && a.data == b.data
}

#[test]
fn truncated_files_give_a_prefix_of_the_messages_and_an_error() {
    let dir = scratch("truncated");
    let (bytes, all) = valid(&dir);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut cuts: Vec<usize> = (0..CASES)
        .map(|_| rng.random_range(0..bytes.len()))
        .collect();
    cuts.extend([0, 1, 7, 8, 9, 16, bytes.len() - 1, bytes.len() - 8]);
    for cut in cuts {
        let what = format!("cut at {cut} of {}", bytes.len());
        let Some(r) = read(&dir, &bytes[..cut], &what) else {
            assert!(
                cut < 8 + 9,
                "{what}: only a file without its first record may be refused"
            );
            continue;
        };
        assert!(r.messages.len() <= all.len(), "{what}");
        for (i, m) in r.messages.iter().enumerate() {
            assert!(
                same(m, &all[i]),
                "{what}: message {i} differs from the original"
            );
        }
        if cut < bytes.len() {
            assert!(r.error.is_some(), "{what}: the damage is reported");
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn corrupted_files_never_panic() {
    let dir = scratch("corrupted");
    let (bytes, all) = valid(&dir);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut reported = 0;
    for case in 0..CASES * 3 {
        let mut b = bytes.clone();
        let kind = case % 4;
        match kind {
            // a few random bytes
            0 => {
                for _ in 0..rng.random_range(1..8) {
                    let i = rng.random_range(0..b.len());
                    b[i] = rng.random();
                }
            }
            // a random range overwritten
            1 => {
                let i = rng.random_range(0..b.len());
                let n = rng.random_range(1..256).min(b.len() - i);
                rng.fill(&mut b[i..i + n]);
            }
            // an absurd 64-bit length or count somewhere (record lengths, chunk sizes)
            2 => {
                let i = rng.random_range(0..b.len() - 8);
                let v: u64 = match rng.random_range(0..3) {
                    0 => u64::MAX,
                    1 => 1 << rng.random_range(20..63),
                    _ => rng.random(),
                };
                b[i..i + 8].copy_from_slice(&v.to_le_bytes());
            }
            // two files spliced
            _ => {
                let i = rng.random_range(8..b.len());
                let j = rng.random_range(8..bytes.len());
                b.truncate(i);
                b.extend_from_slice(&bytes[j..]);
            }
        }
        let what = format!("seed 2 case {case} (kind {kind})");
        if let Some(r) = read(&dir, &b, &what) {
            assert!(r.messages.len() <= all.len() * 2, "{what}");
            reported += r.error.is_some() as usize;
        }
    }
    // the mutations are not all harmless: most are noticed
    assert!(reported > CASES, "only {reported} damaged files reported");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn random_bytes_are_not_mcap() {
    let dir = scratch("random");
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for case in 0..CASES {
        let n = rng.random_range(0..4096);
        let mut b = vec![0u8; n];
        rng.fill(&mut b[..]);
        if case % 2 == 0 && n >= 8 {
            b[..8].copy_from_slice(b"\x89MCAP0\r\n"); // right magic, garbage after
        }
        let what = format!("seed 3 case {case}");
        if let Some(r) = read(&dir, &b, &what) {
            assert!(
                r.messages.is_empty() || r.error.is_some(),
                "{what}: garbage read as a clean file: {} messages, {:?}",
                r.messages.len(),
                &b[..b.len().min(64)]
            );
        }
    }
    // and decode of random bodies never panics
    for _ in 0..CASES {
        let n = rng.random_range(0..512);
        let mut b = vec![0u8; n];
        rng.fill(&mut b[..]);
        let _ = decode::<Truth>(&b);
        let _ = decode::<StageStatus>(&b);
    }
    std::fs::remove_dir_all(&dir).ok();
}
