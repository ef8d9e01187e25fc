//! Resident memory of the pipeline's processes (children of this process, and this process:
//! supervisor + monitor) and the domain's shared memory, sampled while a run flies.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Debug, Default, Clone)]
pub struct Proc {
    /// RSS at the first sample at least `settle` into the run, and at the last one, kB.
    pub rss_start_kb: Option<u64>,
    pub rss_end_kb: u64,
    /// Peak resident memory (VmHWM), kB.
    pub hwm_kb: u64,
    pub start_s: f64,
    pub end_s: f64,
}

#[derive(Debug, Default)]
pub struct Report {
    pub procs: BTreeMap<String, Proc>,
    pub shm_bytes_max: u64,
    pub shm_files_max: usize,
}

fn status_kb(pid: u32, key: &str) -> Option<u64> {
    let t = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    t.lines()
        .find(|l| l.starts_with(key))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

fn name_of(pid: u32) -> Option<String> {
    let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).ok()?;
    let args: Vec<String> = cmd
        .split(|b| *b == 0)
        .map(|a| String::from_utf8_lossy(a).into_owned())
        .collect();
    let exe = std::path::Path::new(args.first()?)
        .file_name()?
        .to_string_lossy()
        .into_owned();
    match exe.as_str() {
        "quad-stage" => args.get(1).cloned(),
        "plant" | "recorder" => Some(exe),
        _ => None, // not a process of the pipeline (e.g. the launcher's `git`)
    }
}

fn children() -> Vec<u32> {
    let me = std::process::id();
    let Ok(rd) = std::fs::read_dir("/proc") else {
        return vec![];
    };
    rd.flatten()
        .filter_map(|e| e.file_name().to_str()?.parse::<u32>().ok())
        .filter(|pid| {
            std::fs::read_to_string(format!("/proc/{pid}/stat"))
                .ok()
                .and_then(|s| {
                    // pid (comm) state ppid ...
                    let rest = &s[s.rfind(')')? + 2..];
                    rest.split_whitespace().nth(1)?.parse::<u32>().ok()
                })
                == Some(me)
        })
        .collect()
}

/// Bytes (allocated) and count of the domain's files in /dev/shm.
pub fn shm(pipeline: &str) -> (u64, usize) {
    use std::os::unix::fs::MetadataExt;
    let prefix = runtime::prefix_of(pipeline);
    let mut bytes = 0;
    let mut n = 0;
    if let Ok(rd) = std::fs::read_dir("/dev/shm") {
        for e in rd.flatten() {
            if e.file_name().to_string_lossy().starts_with(&prefix) {
                if let Ok(m) = e.metadata() {
                    bytes += m.blocks() * 512;
                    n += 1;
                }
            }
        }
    }
    (bytes, n)
}

pub struct Sampler {
    stop: Arc<AtomicBool>,
    handle: std::thread::JoinHandle<Report>,
}

impl Sampler {
    /// Samples every `every` until stopped; start values are taken after `settle`.
    pub fn start(pipeline: &str, every: Duration, settle: Duration) -> Sampler {
        let stop = Arc::new(AtomicBool::new(false));
        let pipeline = pipeline.to_string();
        // this process (it hosts the monitor) ran the bench's earlier rows, the harness
        // keeping a whole 306 s trace among them: reset its peak RSS so that VmHWM is this
        // run's (Linux: "5" to clear_refs)
        if let Err(e) = std::fs::write("/proc/self/clear_refs", "5") {
            tracing::warn!("cannot reset this process's peak RSS: {e}");
        }
        let s = stop.clone();
        let handle = std::thread::spawn(move || {
            let mut r = Report::default();
            let t0 = Instant::now();
            while !s.load(Ordering::SeqCst) {
                let t = t0.elapsed();
                let mut pids: Vec<(u32, String)> = children()
                    .into_iter()
                    .filter_map(|p| Some((p, name_of(p)?)))
                    .collect();
                pids.push((
                    std::process::id(),
                    "flightctl (supervisor + monitor)".into(),
                ));
                for (pid, name) in pids {
                    let (Some(rss), Some(hwm)) =
                        (status_kb(pid, "VmRSS:"), status_kb(pid, "VmHWM:"))
                    else {
                        continue;
                    };
                    let e = r.procs.entry(name).or_default();
                    if t >= settle && e.rss_start_kb.is_none() {
                        e.rss_start_kb = Some(rss);
                        e.start_s = t.as_secs_f64();
                    }
                    e.rss_end_kb = rss;
                    e.end_s = t.as_secs_f64();
                    e.hwm_kb = e.hwm_kb.max(hwm);
                }
                let (b, n) = shm(&pipeline);
                r.shm_bytes_max = r.shm_bytes_max.max(b);
                r.shm_files_max = r.shm_files_max.max(n);
                std::thread::sleep(every);
            }
            r
        });
        Sampler { stop, handle }
    }

    pub fn finish(self) -> Report {
        self.stop.store(true, Ordering::SeqCst);
        self.handle.join().unwrap_or_default()
    }
}
