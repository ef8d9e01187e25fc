//! Soak: a long real-time hover with the recorder. No sample lost or missed (`summary.json`
//! monitor_samples_missed, the monitor's sequence counters, and recording_samples_lost, the
//! recorder's own, `recorder.json` lost_total),
//! no restart, the resident memory (VmRSS from /proc) of every process flat — the mean of the
//! first window against the mean of the last, with a small margin — and no growth of the
//! pipeline's /dev/shm (file count and total size).
//!
//! `flightctl` included: its monitor scores the run as it flies and streams truth.bin, in
//! bounded memory.
//!
//! The recorder is flat like the stages since its .rrd is written without footer (the footer's
//! chunk manifest grew it by ~150 kB/s), its 3D trail is short and logged at 2 Hz, and its MCAP
//! chunks are 512 KiB (the writer's chunk index: ~1 kB per second of flight), RELIABILITY.md
//! finding 9.
//!
//! Default: ~40 s (32 s hover), sampled every 2 s, windows of 8 s, looser margins. The long
//! variant, 10 minutes (590 s hover, sampled every 10 s, windows of 60 s) is `#[ignore]`:
//! `cargo test --release -p integration-tests --test soak -- --ignored`.

use integration_tests::*;
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

struct Soak {
    tag: &'static str,
    hover_s: u64,
    sample_s: f64,
    window_s: f64,
    /// Allowed growth of a process's mean RSS, last window against first: relative, and kB.
    rel: f64,
    abs_kb: f64,
}

#[derive(Default)]
struct Series {
    exe: String,
    /// (wall seconds since the supervisor came up, VmRSS kB)
    rss: Vec<(f64, u64)>,
}

fn mean_in(s: &[(f64, u64)], from: f64, to: f64) -> Option<f64> {
    let v: Vec<f64> = s
        .iter()
        .filter(|(t, _)| (from..to).contains(t))
        .map(|(_, r)| *r as f64)
        .collect();
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

fn soak(p: Soak) {
    let out = scratch(p.tag);
    let name = pipeline(p.tag);
    let mut child = spawn_flightctl(&[
        "run",
        "--realtime",
        "--duration",
        &p.hover_s.to_string(),
        "--pipeline",
        &name,
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ]);
    let launcher = child.id() as i32;
    wait_supervisor(&out);
    let t0 = Instant::now();
    let mut series: BTreeMap<i32, Series> = BTreeMap::new();
    // (t, files, bytes) of the pipeline's /dev/shm
    let mut shm: Vec<(f64, usize, u64)> = vec![];
    let mut next = 0.0;
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        let t = t0.elapsed().as_secs_f64();
        if t >= next {
            next += p.sample_s;
            let mut procs = processes_of(&name);
            procs.push((launcher, "flightctl".into()));
            for (pid, exe) in procs {
                if let Some(kb) = rss_kb(pid) {
                    let s = series.entry(pid).or_default();
                    s.exe = exe;
                    s.rss.push((t, kb));
                }
            }
            let (n, bytes) = shm_usage(&name);
            shm.push((t, n, bytes));
        }
        assert!(
            t < p.hover_s as f64 * 3.0 + 120.0,
            "{name}: the run does not end"
        );
        std::thread::sleep(Duration::from_millis(200));
    };
    let end = t0.elapsed().as_secs_f64();
    assert!(status.success(), "{name}: flightctl run failed");
    assert_no_shm(&name);
    let dir = run_dir(&out);
    let s = summary(&dir);
    assert_eq!(s["completed"], true, "{s}");
    assert_eq!(s["metrics"]["collision"], false, "{}", s["metrics"]);
    assert_eq!(s["metrics"]["landed"], true, "{}", s["metrics"]);
    assert_eq!(
        s["restarts"].as_array().unwrap().len(),
        0,
        "{}",
        s["restarts"]
    );
    assert_eq!(s["monitor_samples_missed"], 0, "monitor: samples missed");
    assert_eq!(s["recording_samples_lost"], 0, "recording: samples lost");
    let rec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("recorder.json")).unwrap()).unwrap();
    assert_eq!(
        rec["lost_total"], 0,
        "recorder: samples lost {}",
        rec["lost"]
    );
    let ticks = s["metrics"]["ticks"].as_u64().unwrap();
    assert!(
        rec["counts"]["quad/truth"].as_u64().unwrap() + 2 >= ticks,
        "recorder saw {} truth samples of {ticks} ticks",
        rec["counts"]["quad/truth"]
    );

    // windows: the first starts after one sample of warm-up (start-up allocations); the last
    // ends before the landing and shutdown (the last ~8 s of the run: descent, exit)
    let first = (p.sample_s, p.sample_s + p.window_s);
    let last_end = end - 8.0;
    let last = (last_end - p.window_s, last_end);
    assert!(
        last.0 > first.1,
        "run too short for two windows: {end:.0} s"
    );
    let mut stages = 0;
    let mut report = vec![];
    let mut grew = vec![];
    for (pid, se) in &series {
        let (Some(a), Some(b)) = (
            mean_in(&se.rss, first.0, first.1),
            mean_in(&se.rss, last.0, last.1),
        ) else {
            continue; // a short-lived process (a `flightctl status` of someone else)
        };
        // (last window's mid − first window's mid) s
        let dt = (last.0 + last.1 - first.0 - first.1) / 2.0;
        if *pid != launcher {
            stages += 1;
        }
        let allowed = a * (1.0 + p.rel) + p.abs_kb;
        report.push(format!(
            "{} (pid {pid}): {:.0} -> {:.0} kB over {dt:.0} s (allowed {:.0})",
            se.exe, a, b, allowed
        ));
        if b > allowed {
            grew.push(format!(
                "{} (pid {pid}) grew from {a:.0} to {b:.0} kB (allowed {allowed:.0}): {:?}",
                se.exe, se.rss
            ));
        }
    }
    for r in &report {
        eprintln!("{} {r}", p.tag);
    }
    // plant, 5 stages, recorder: each one sampled in both windows (no restart)
    assert!(
        stages >= 7,
        "only {stages} stage processes sampled in both windows: {report:?}"
    );
    assert!(
        report.iter().any(|r| r.starts_with("flightctl")),
        "the launcher was not sampled: {report:?}"
    );
    // /dev/shm: no more files and bytes at the end than at the start
    let window_max = |w: (f64, f64)| {
        shm.iter()
            .filter(|(t, _, _)| (w.0..w.1).contains(t))
            .fold((0usize, 0u64), |m, (_, n, b)| (m.0.max(*n), m.1.max(*b)))
    };
    let (n0, b0) = window_max(first);
    let (n1, b1) = window_max(last);
    assert!(n0 > 0 && b0 > 0, "no /dev/shm files sampled: {shm:?}");
    assert!(
        n1 <= n0 && b1 <= b0,
        "{name}: /dev/shm grew from {n0} files / {b0} B to {n1} / {b1}: {shm:?}"
    );
    eprintln!(
        "soak {}: {end:.0} s wall, {ticks} ticks, {} samples of {} processes, 0 lost \
         (monitor and recorder, {} recorded), /dev/shm {n0} files {b0} B -> {n1} files {b1} B, \
         late {} missed {}",
        p.tag,
        shm.len(),
        series.len(),
        rec["mcap_messages"],
        s["late_commands"],
        s["missed_commands"]
    );
    assert!(grew.is_empty(), "{name}: memory grew:\n{}", grew.join("\n"));
}

#[test]
fn soak_40_s_real_time_with_recorder() {
    soak(Soak {
        tag: "soak40",
        hover_s: 32,
        sample_s: 2.0,
        window_s: 8.0,
        rel: 0.10,
        abs_kb: 2048.0,
    });
}

/// The long variant: 10 minutes of real time.
#[test]
#[ignore]
fn soak_10_min_real_time_with_recorder() {
    soak(Soak {
        tag: "soak600",
        hover_s: 590,
        sample_s: 10.0,
        window_s: 60.0,
        rel: 0.03,
        abs_kb: 1024.0,
    });
}
