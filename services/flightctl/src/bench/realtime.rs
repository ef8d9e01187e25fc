//! The real-time rows: sensor→actuator latency measured by the plant, recorder off and on,
//! under the defaults and each tuning profile, on the quiet machine and beside two busy loops;
//! the recorder's CPU; and the memory of the pipeline's processes.

use super::memory;
use super::table::{fmt3, row, Row};
use super::{with_env, Bed, Env, RT_TUNED};
use crate::launcher::{self, RunOptions};
use anyhow::Result;
use runtime::Clock;

/// The tuned profile with one of its measures off, a "before" row: [`RT_TUNED`] with the
/// chain left to the kernel's placement (`QUAD_RT_PIN=off`). A unit test keeps it
/// [`RT_TUNED`] but for that one.
pub const RT_TUNED_BEFORE: &[(&str, &str)] = &[
    ("QUAD_RT_SPIN_US", "400"),
    ("QUAD_RT_PRIORITY", "10"),
    ("QUAD_RT_CPU_LATENCY_US", "0"),
    ("QUAD_RT_PIN", "off"),
];

// real time: the stages and the plant wake in the WaitSet, not on the doorbells
const RT_NO_BELLS: Env = &[("QUAD_BELLS", "0")];
// real time: the plant, the stages and the monitor on the normal scheduler
const RT_NORMAL_SCHEDULER: Env = &[("QUAD_RT_PRIORITY", "0")];

/// Busy loops, one thread each at the normal priority, that keep CPUs runnable until dropped:
/// the machine doing other work (a build, a browser) beside a flight.
pub struct BusyLoops {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl BusyLoops {
    pub fn start(n: usize) -> BusyLoops {
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let threads = (0..n)
            .map(|_| {
                let stop = stop.clone();
                std::thread::spawn(move || {
                    let mut x = 0u64;
                    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                        x = std::hint::black_box(
                            x.wrapping_mul(6364136223846793005).wrapping_add(1),
                        );
                    }
                })
            })
            .collect();
        BusyLoops { stop, threads }
    }
}

impl Drop for BusyLoops {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// Busy loops beside the busy profiles' flights: one per CPU of the reference machine.
const BUSY_LOOPS: usize = 2;

/// Runs of the tuned profile and of its "before" row, recorder off and on each (interleaved,
/// round by round).
const RT_TUNED_RUNS: usize = 3;

/// One real-time flight of the bench: the launcher's summary, the plant's latency statistics
/// and the host's steal over it.
struct RtRun {
    summary: launcher::Summary,
    plant: serde_json::Value,
    steal: Option<u64>,
}

impl RtRun {
    /// p50 / p99 / max sensor→actuator latency, µs.
    fn latency(&self) -> [f64; 3] {
        let l = &self.plant["sensor_to_actuator_us"];
        ["p50", "p99", "max"].map(|k| l[k].as_f64().unwrap_or(0.0))
    }

    /// The run of median p99 (the upper one of an even count).
    fn median_p99(runs: &[RtRun]) -> &RtRun {
        let mut order: Vec<&RtRun> = runs.iter().collect();
        order.sort_by(|a, b| a.latency()[1].total_cmp(&b.latency()[1]));
        order[order.len() / 2]
    }
}

/// A profile of the real-time rows: the label's suffix, the environment, how many times it
/// flies, the sides it flies (recorder off, on; the off row is the on/off reference of the on
/// row) and whether [`BUSY_LOOPS`] busy loops run beside it.
struct Profile {
    suffix: &'static str,
    env: Env,
    runs: usize,
    sides: &'static [bool],
    busy: bool,
}

impl Profile {
    /// The defaults on the quiet machine (the memory rows sample their recording run).
    fn plain(&self) -> bool {
        self.env.is_empty() && !self.busy
    }
}

/// Defaults first, then their "before" rows, then the tuned profile with the chain not pinned,
/// then the tuned profile; each profile flies recorder off then on, or the one side its
/// `sides` give it. Then, beside two busy loops, recorder on as `flightctl run` flies: the
/// defaults, the defaults on the normal scheduler, the tuned profile (one run each). The
/// tuned profile, whose p99s the goals judge, and its "before" row fly their pairs
/// `RT_TUNED_RUNS` times, interleaved round by round (off, on, …) and report the run of median
/// p99 of each side: one 21 s run's p99 (its ~107th-slowest tick) follows the host's stalls,
/// which hit either side. Observer batching is compared by the lockstep rows only, to keep the
/// bench within its 10 minutes.
fn profiles(quick: bool) -> [Profile; 8] {
    let tuned_runs = if quick { 1 } else { RT_TUNED_RUNS };
    let both: &[bool] = &[false, true];
    let profile = |suffix, env, runs, sides, busy| Profile {
        suffix,
        env,
        runs,
        sides,
        busy,
    };
    [
        profile("", &[], 1, both, false),
        // compared with the defaults' recorder-off row
        profile(", before: no doorbells", RT_NO_BELLS, 1, &[false], false),
        profile(
            ", before: the normal scheduler",
            RT_NORMAL_SCHEDULER,
            1,
            &[false],
            false,
        ),
        profile(
            ", tuned, before: the chain not pinned",
            RT_TUNED_BEFORE,
            tuned_runs,
            both,
            false,
        ),
        profile(", tuned", RT_TUNED, tuned_runs, both, false),
        profile(", two busy loops", &[], 1, &[true], true),
        profile(
            ", two busy loops, before: the normal scheduler",
            RT_NORMAL_SCHEDULER,
            1,
            &[true],
            true,
        ),
        profile(", two busy loops, tuned", RT_TUNED, 1, &[true], true),
    ]
}

pub(super) fn rows(bed: &Bed) -> Result<Vec<Row>> {
    std::fs::create_dir_all(&bed.scratch)?;
    let profiles = profiles(bed.quick);
    let (flown, mem) = fly_profiles(bed, &profiles)?;
    let mut rows = latency_rows(&profiles, &flown);
    if let Some((m, hover)) = mem {
        rows.extend(memory_rows(&bed.name, &m, hover));
    }
    Ok(rows)
}

/// A real-time run of the bench's pipeline.
pub(super) fn options(bed: &Bed, record: bool, hover: f64) -> RunOptions {
    bed.options(Clock::Realtime, record, hover, None)
}

/// Flies `opts` with the plant's statistics written to the scratch folder (`tag` names the
/// file); returns the summary and the statistics.
pub(super) fn fly(
    bed: &Bed,
    opts: &RunOptions,
    tag: &str,
) -> Result<(launcher::Summary, serde_json::Value)> {
    let stats = bed.scratch.join(format!("plant-{tag}.json"));
    std::env::set_var("QUAD_PLANT_STATS", &stats);
    let r = launcher::run(opts);
    std::env::remove_var("QUAD_PLANT_STATS");
    let (dir, s) = r?;
    let j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&stats)?)?;
    let _ = std::fs::copy(&stats, dir.join("plant.json"));
    Ok((s, j))
}

/// The runs of each profile: recorder off, recorder on.
type Flown = Vec<[Vec<RtRun>; 2]>;

/// The runs of each profile, recorder off and on, flown round by round: a profile of several
/// runs flies one pair a round, interleaved with the others that fly that round (the tuned
/// profile and its "before" row alike). The defaults' first recording run is also sampled for
/// memory (returned with its hover time).
fn fly_profiles(bed: &Bed, profiles: &[Profile]) -> Result<(Flown, Option<(memory::Report, f64)>)> {
    let hover_rt = if bed.quick { 1.0 } else { 16.0 };
    let mut mem = None;
    let mut flown: Flown = profiles.iter().map(|_| [vec![], vec![]]).collect();
    let rounds = profiles.iter().map(|p| p.runs).max().unwrap_or(1);
    for rep in 0..rounds {
        for (i, p) in profiles.iter().enumerate() {
            if rep >= p.runs {
                continue;
            }
            let plain = p.plain();
            for &record in p.sides {
                let hover = if record && bed.long && plain {
                    600.0
                } else {
                    hover_rt
                };
                let sample = record && plain && rep == 0;
                let sampler = sample.then(|| {
                    memory::Sampler::start(
                        &bed.name,
                        std::time::Duration::from_millis(200),
                        std::time::Duration::from_secs(2),
                    )
                });
                let tag = format!("{i}-{record}-{rep}");
                let busy = p.busy.then(|| BusyLoops::start(BUSY_LOOPS));
                let steal0 = steal_ms();
                let r = with_env(p.env, || fly(bed, &options(bed, record, hover), &tag));
                let steal = steal_ms().zip(steal0).map(|(b, a)| b.saturating_sub(a));
                drop(busy);
                if let Some(s) = sampler {
                    mem = Some((s.finish(), hover));
                }
                let (s, j) = r?;
                flown[i][record as usize].push(RtRun {
                    summary: s,
                    plant: j,
                    steal,
                });
            }
        }
    }
    Ok((flown, mem))
}

/// The latency row of each profile and side (with the recorder's CPU on the recording side).
fn latency_rows(profiles: &[Profile], flown: &Flown) -> Vec<Row> {
    let mut rows = Vec::new();
    let mut reference_p99 = 0.0;
    let mut default_off: Option<[f64; 3]> = None;
    for (p, flown) in profiles.iter().zip(flown) {
        for &record in p.sides {
            let all = &flown[record as usize];
            let r = RtRun::median_p99(all);
            let lat = r.latency();
            // the defaults' recorder-off row against the rows with one of their mechanisms off
            let what = if p.env == RT_NO_BELLS {
                Some("doorbells")
            } else if p.env == RT_NORMAL_SCHEDULER && !p.busy {
                Some("SCHED_FIFO")
            } else {
                None
            };
            let vs_default = match (what, default_off) {
                (Some(what), Some(d)) => format!(
                    "; the defaults' ({what}) p50 {:.2}×, p99 {:.2}× this",
                    d[0] / lat[0].max(1e-9),
                    d[1] / lat[1].max(1e-9)
                ),
                _ => String::new(),
            };
            let busy = if p.busy {
                format!(
                    "; {BUSY_LOOPS} busy loops beside it; {} samples lost from the recording, {} missed by the monitor",
                    r.summary.recording_samples_lost.unwrap_or(0),
                    r.summary.monitor_samples_missed
                )
            } else {
                String::new()
            };
            if !record && p.sides.len() > 1 {
                reference_p99 = lat[1];
                if p.env.is_empty() {
                    default_off = Some(lat);
                }
            }
            let on_off = if record && !p.busy {
                format!("; p99 on/off = {:.2}", lat[1] / reference_p99.max(1e-9))
            } else {
                String::new()
            };
            rows.push(latency_row(
                p,
                record,
                all,
                r,
                &(vs_default + &on_off + &busy),
            ));
            if record && !p.busy {
                if let Some(rec) = &r.summary.recorder {
                    let cpu = rec["cpu_s"].as_f64().unwrap_or(0.0);
                    rows.push(row(
                        &format!("recorder CPU, real time{}", p.suffix),
                        format!("{:.0} % of one core", 100.0 * cpu / r.summary.wall_s),
                        &format!("{cpu:.2} s CPU in {:.1} s wall", r.summary.wall_s),
                    ));
                }
            }
        }
    }
    rows
}

/// The latency row of profile `p`'s side `record`: the run `r` of median p99 of `all`;
/// `compared` is the note's comparison with the reference rows.
fn latency_row(p: &Profile, record: bool, all: &[RtRun], r: &RtRun, compared: &str) -> Row {
    let tuned = p.env.iter().any(|(k, _)| k.starts_with("QUAD_RT_"));
    let l = &r.plant["sensor_to_actuator_us"];
    let label = format!(
        "real-time sensor→actuator, recorder {}{}",
        if record { "on" } else { "off" },
        p.suffix
    );
    let of_runs = if all.len() > 1 {
        let p99s: Vec<String> = all
            .iter()
            .map(|r| format!("{:.0}", r.latency()[1]))
            .collect();
        format!(
            "; median p99 of {} interleaved runs ({} µs)",
            all.len(),
            p99s.join(", ")
        )
    } else {
        String::new()
    };
    let settings = if tuned {
        let vars: Vec<String> = p.env.iter().map(|(k, v)| format!("{k}={v}")).collect();
        format!("; {}", vars.join(" "))
    } else {
        String::new()
    };
    row(
        &label,
        fmt3(r.latency()),
        &format!(
            "IMU of tick k published → command of tick k received by the plant; {} of {} ticks, {} late, {} missed{}{}{}{}",
            l["n"],
            r.plant["published"],
            r.plant["late"],
            r.plant["missed"],
            r.steal
                .map(|ms| format!("; host steal {ms} ms"))
                .unwrap_or_default(),
            of_runs,
            compared,
            settings
        ),
    )
}

/// Peak and settled resident memory of each process, and the domain's shared memory.
fn memory_rows(name: &str, m: &memory::Report, hover: f64) -> Vec<Row> {
    let mut rows = Vec::new();
    for (proc_name, p) in &m.procs {
        rows.push(row(
            &format!("peak RSS {proc_name}"),
            format!("{:.1} MiB", p.hwm_kb as f64 / 1024.0),
            &format!(
                "VmHWM; RSS {:.1} → {:.1} MiB from {:.0} s to {:.0} s (real time, recorder on, hover {hover:.0} s)",
                p.rss_start_kb.unwrap_or(0) as f64 / 1024.0,
                p.rss_end_kb as f64 / 1024.0,
                p.start_s,
                p.end_s
            ),
        ));
    }
    rows.push(row(
        "shared memory in use",
        format!("{:.1} MiB", m.shm_bytes_max as f64 / 1048576.0),
        &format!(
            "/dev/shm/{}* (allocated blocks), {} files",
            runtime::prefix_of(name),
            m.shm_files_max
        ),
    ));
    rows
}

/// CPU time the hypervisor took from this machine's CPUs so far (the `steal` column of
/// /proc/stat, all CPUs), ms: a real-time row's tail is the host's when this grows by as much
/// as the tail is long.
fn steal_ms() -> Option<u64> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let cpu = stat.lines().find(|l| l.starts_with("cpu "))?;
    let ticks: u64 = cpu.split_whitespace().nth(8)?.parse().ok()?;
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as u64;
    Some(ticks * 1000 / hz)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The tuned "before" row differs from the tuned profile in the setting its label names
    /// and nothing else, whatever the profile becomes.
    #[test]
    fn the_tuned_before_row_is_the_tuned_profile_but_for_its_change() {
        let changed = [("QUAD_RT_PIN", "off")];
        let mut expected: Vec<(&str, &str)> = RT_TUNED
            .iter()
            .copied()
            .filter(|(k, _)| !changed.iter().any(|(c, _)| c == k))
            .chain(changed)
            .collect();
        let mut before = RT_TUNED_BEFORE.to_vec();
        expected.sort();
        before.sort();
        assert_eq!(before, expected);
        assert!(RT_TUNED.contains(&("QUAD_RT_PIN", "chain")));
    }
}
