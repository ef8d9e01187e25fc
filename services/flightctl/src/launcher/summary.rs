//! What a run of `flightctl run` leaves: the [`Summary`] (written to the run folder's
//! summary.json) and the short summary printed for people.

use super::swap::SwapRecord;
use super::{git_revision, RunOptions};
use crate::monitor;
use crate::trace::Metrics;
use anyhow::Result;
use ipc_types::*;
use quad_config::StackConfig;
use serde::Serialize;
use std::path::Path;
use std::time::Duration;

#[derive(Debug, Serialize)]
pub struct Summary {
    pub pipeline: String,
    pub clock: String,
    pub seed: u64,
    pub vehicle: String,
    pub noise: bool,
    pub hover_duration_requested_s: f64,
    pub git_revision: String,
    pub layout_version: u64,
    pub started_unix_s: f64,
    pub wall_s: f64,
    /// Of `wall_s`: from the start to the plant's spawn (the monitor, the stages and the
    /// recorder started), and from the plant's end to the last process reaped.
    pub startup_s: f64,
    pub shutdown_s: f64,
    pub sim_s: f64,
    /// Sim seconds per wall second.
    pub speed: f64,
    /// Samples published that the recording does not hold (the recorder's `lost_total`, or,
    /// when it restarted or wrote no report, what no segment holds); `None` without recording.
    pub recording_samples_lost: Option<u64>,
    /// Samples the supervisor's monitor did not read (overwritten in its buffers before it
    /// woke): those of the truth topic are missing from truth.bin and from the metrics. Not a
    /// loss of the recording.
    pub monitor_samples_missed: u64,
    pub completed: bool,
    pub metrics: Metrics,
    pub lifecycle_events: usize,
    /// The events of the flight itself, in order: the mixer's failsafe changes and the
    /// commander's own landings (low battery, lost flow), as (stage, event, tick, text).
    pub flight_events: Vec<(String, String, u64, String)>,
    /// Real time only: commands that arrived after their tick, and ticks without a fresh command.
    pub late_commands: Option<u64>,
    pub missed_commands: Option<u64>,
    /// Real time only: the SCHED_FIFO priority asked for, whether the system allowed it, and
    /// the policy and priority each process had in flight.
    pub scheduling: Option<super::SchedulingReport>,
    /// Stage restarts by the supervisor: (stage, tick, reason).
    pub restarts: Vec<(String, u64, String)>,
    /// Hot swaps: stage, hand-over tick, binary, overrides, time from request to hand-over.
    pub swaps: Vec<SwapRecord>,
    /// The recorder's report (messages per topic, samples lost, bytes, CPU), when recording:
    /// the first segment's.
    pub recorder: Option<serde_json::Value>,
    /// A recording in more than one segment (the recorder restarted), or whose recorder wrote
    /// no report: what its segments hold, read from the files.
    pub recording: Option<RecordingReport>,
    /// Lockstep with the stages on one CPU (the recording split): how they hand a tick on.
    pub handover: Option<HandoverReport>,
    pub config: StackConfig,
}

impl Summary {
    /// The summary of a run of `opts` on `cfg` into `dir`, started at `started` (Unix time),
    /// that took `wall` s: what the monitor `observed`, and the recorder's report in `dir`.
    pub fn of_run(
        opts: &RunOptions,
        cfg: StackConfig,
        dir: &Path,
        started: Duration,
        wall: f64,
        observed: &monitor::Observed,
        completed: bool,
    ) -> Summary {
        let recorder: Option<serde_json::Value> =
            std::fs::read_to_string(dir.join("recorder.json"))
                .ok()
                .and_then(|t| serde_json::from_str(&t).ok());
        if opts.record && recorder.is_none() && recording::segments(dir).len() < 2 {
            tracing::warn!("the recorder wrote no report");
        }
        let recording = opts
            .record
            .then(|| RecordingReport::of_run(dir, recorder.is_none()))
            .flatten();
        let rec_lost = match &recording {
            Some(r) => Some(r.unrecorded_total),
            None => recorder.as_ref().and_then(|r| r["lost_total"].as_u64()),
        };
        let metrics = observed.metrics.clone();
        let sim_s = metrics.sim_time_s;
        Summary {
            pipeline: opts.pipeline.clone(),
            clock: format!("{:?}", opts.clock).to_lowercase(),
            seed: opts.seed,
            vehicle: opts.vehicle.clone(),
            noise: opts.noise,
            hover_duration_requested_s: opts.duration,
            git_revision: git_revision(),
            layout_version: LAYOUT_VERSION,
            started_unix_s: started.as_secs_f64(),
            wall_s: wall,
            startup_s: observed.startup_s,
            shutdown_s: observed.shutdown_s,
            sim_s,
            speed: if wall > 0.0 { sim_s / wall } else { 0.0 },
            recording_samples_lost: rec_lost,
            monitor_samples_missed: observed.lost,
            completed,
            metrics,
            lifecycle_events: observed.lifecycle_events,
            flight_events: flight_events(&observed.lifecycle),
            late_commands: plant_count(observed, "late"),
            missed_commands: plant_count(observed, "missed"),
            scheduling: observed.scheduling.clone(),
            restarts: observed.restarts.clone(),
            swaps: observed.swaps.clone(),
            recorder,
            recording,
            handover: observed.handover.clone(),
            config: cfg,
        }
    }

    /// Writes summary.json into the run folder `dir`.
    pub fn write(&self, dir: &Path) -> Result<()> {
        std::fs::write(
            dir.join("summary.json"),
            serde_json::to_string_pretty(self)?,
        )?;
        Ok(())
    }
}

/// What the segments of a recording hold ([`recording::Coverage`]).
#[derive(Debug, Clone, Serialize)]
pub struct RecordingReport {
    /// Each segment: file, messages, first and last truth tick, what was damaged.
    pub segments: Vec<recording::Segment>,
    /// Between consecutive segments: the last truth tick of one, the first of the next, and
    /// the sim time between them that no segment holds.
    pub gaps: Vec<GapReport>,
    /// Samples published that no segment holds, per topic and in all.
    pub unrecorded: std::collections::BTreeMap<String, u64>,
    pub unrecorded_total: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct GapReport {
    pub after_tick: u64,
    pub before_tick: u64,
    pub unrecorded_s: f64,
}

impl RecordingReport {
    /// The report of the recording in `dir`, if it has more than one segment or `unreported`
    /// (its recorder wrote no report); `None` otherwise, or when the files cannot be read.
    fn of_run(dir: &Path, unreported: bool) -> Option<RecordingReport> {
        if recording::segments(dir).len() < 2 && !unreported {
            return None;
        }
        let c = recording::Coverage::of_run(dir)
            .map_err(|e| tracing::warn!("the recording's segments: {e:#}"))
            .ok()?;
        Some(RecordingReport {
            gaps: c
                .gaps()
                .into_iter()
                .map(|(after_tick, before_tick)| GapReport {
                    after_tick,
                    before_tick,
                    unrecorded_s: before_tick.saturating_sub(after_tick + 1) as f64 * TICK_S,
                })
                .collect(),
            unrecorded_total: c.unrecorded_total(),
            unrecorded: c.unrecorded,
            segments: c.segments,
        })
    }
}

/// The hand-over of a lockstep pipeline whose plant and stages share one CPU
/// ([`runtime::handover`]): what was flown, and how it was chosen.
#[derive(Debug, Clone, Serialize)]
pub struct HandoverReport {
    /// `sleep` (on the doorbells) or `yield` (poll, yielding the CPU, then sleep).
    pub handover: String,
    /// The CPU the stages share.
    pub cpu: usize,
    /// `measured` (by the plant, in the run), `QUAD_HANDOVER` or `QUAD_SPIN_US` (set by the
    /// user), or `not measured` (a run too short for the measurement, or no doorbells: sleep).
    pub source: String,
    /// The plant's last measurement: µs of wall time per tick with each hand-over.
    pub sleep_tick_us: Option<f64>,
    pub yield_tick_us: Option<f64>,
    /// Measurements in the run (one after start-up, then every 50 s of sim).
    pub measurements: usize,
}

impl HandoverReport {
    /// One line for people.
    pub fn text(&self) -> String {
        match (self.sleep_tick_us, self.yield_tick_us) {
            (Some(s), Some(y)) => format!(
                "{} on CPU {} (measured: a tick {s:.1} µs sleeping on the doorbells, {y:.1} µs yielding)",
                self.handover, self.cpu
            ),
            _ => format!("{} on CPU {} ({})", self.handover, self.cpu, self.source),
        }
    }
}

/// What the run's hand-over was: from the plant's HANDOVER lifecycle events, or
/// `QUAD_HANDOVER`.
pub(super) fn handover_report(
    cpu: Option<usize>,
    fixed: Option<runtime::handover::Handover>,
    lifecycle: &[StageStatus],
) -> Option<HandoverReport> {
    let cpu = cpu?;
    let measured: Vec<_> = lifecycle
        .iter()
        .filter(|e| e.stage == Stage::Plant as u64 && e.event == lifecycle::HANDOVER)
        .filter_map(|e| runtime::handover::parse_report(&e.text()))
        .collect();
    let report = |h: &str, source: &str, s: Option<f64>, y: Option<f64>| HandoverReport {
        handover: h.to_string(),
        cpu,
        source: source.to_string(),
        sleep_tick_us: s,
        yield_tick_us: y,
        measurements: measured.len(),
    };
    // QUAD_SPIN_US overrides both (every stage polls that long, and the plant measures nothing)
    let spin_set = std::env::var("QUAD_SPIN_US")
        .ok()
        .and_then(|v| v.parse::<u64>().ok());
    Some(match (spin_set, fixed, measured.last()) {
        (Some(us), _, _) => report(
            if us > 0 { "yield" } else { "sleep" },
            "QUAD_SPIN_US",
            None,
            None,
        ),
        (None, Some(h), _) => report(h.name(), runtime::handover::VAR, None, None),
        (None, None, Some((h, s, y))) => report(h.name(), "measured", Some(*s), Some(*y)),
        (None, None, None) => report(
            "sleep",
            "not measured: a short run, or no doorbells",
            None,
            None,
        ),
    })
}

/// A `key=N` count from the plant's EXIT lifecycle text (real time: late, missed).
fn plant_count(obs: &monitor::Observed, key: &str) -> Option<u64> {
    let exit = obs
        .lifecycle
        .iter()
        .rev()
        .find(|e| e.stage == Stage::Plant as u64 && e.event == lifecycle::EXIT)?;
    exit.text().split_whitespace().find_map(|kv| {
        kv.strip_prefix(&format!("{key}="))
            .and_then(|v| v.parse().ok())
    })
}

/// The lifecycle events of the flight itself (failsafe, low battery, lost flow).
fn flight_events(lifecycle: &[StageStatus]) -> Vec<(String, String, u64, String)> {
    lifecycle
        .iter()
        .filter(|e| {
            matches!(
                e.event,
                lifecycle::FAILSAFE | lifecycle::LOW_BATTERY | lifecycle::FLOW_LOST
            )
        })
        .map(|e| {
            (
                STAGES.get(e.stage as usize).unwrap_or(&"?").to_string(),
                lifecycle::NAMES
                    .get(e.event as usize)
                    .unwrap_or(&"?")
                    .to_string(),
                e.header.tick,
                e.text(),
            )
        })
        .collect()
}

/// Prints the short human summary.
pub fn print_summary(dir: &Path, s: &Summary) {
    let m = &s.metrics;
    println!("run folder   {}", dir.display());
    println!(
        "mission      {} (hover {:.1} s within {:.2} m of the commanded height, of {:.1} s requested; airborne {:.1} s){}{}",
        match m.end_reason.as_str() {
            "landed" => "landed".to_string(),
            "not_landed" => "did not land".to_string(),
            r => format!("ended: {r}"),
        },
        m.hover_s,
        m.hover_band_m,
        s.hover_duration_requested_s,
        m.airborne_s,
        if m.collision {
            format!(", COLLISION at {:.2} m/s", m.impact_speed)
        } else {
            String::new()
        },
        if m.crash {
            format!(", CRASH at {:.2} m/s", m.impact_speed)
        } else {
            String::new()
        },
    );
    if let Some(f) = &m.failure {
        println!("FAILED       {} at {:.2} s", f.reason, f.time_s);
    }
    for (stage, event, tick, text) in &s.flight_events {
        println!("event        {stage} {event} at tick {tick}: {text}");
    }
    println!(
        "drift        max {:.3} m from start, {:.3} m at end of hover; max tilt {:.1} deg",
        m.max_horizontal_m, m.final_horizontal_m, m.max_tilt_deg
    );
    println!(
        "RMS error    roll {:.2} deg, pitch {:.2} deg, yaw {:.2} deg, height {:.1} mm, vz {:.3} m/s, vxy {:.3} m/s, position {:.3} m",
        m.rms_roll_deg, m.rms_pitch_deg, m.rms_yaw_deg, m.rms_height_m * 1e3, m.rms_vz_m_s, m.rms_vxy_m_s, m.rms_position_m
    );
    println!(
        "speed        {:.1} s sim in {:.1} s wall ({:.0}x real time, {})",
        s.sim_s, s.wall_s, s.speed, s.clock
    );
    println!(
        "samples      {}, {} missed by the monitor",
        match s.recording_samples_lost {
            Some(n) => format!("{n} lost from the recording"),
            None => "not recorded".to_string(),
        },
        s.monitor_samples_missed
    );
    if let (Some(late), Some(missed)) = (s.late_commands, s.missed_commands) {
        println!("commands     {late} late, {missed} missed");
    }
    if let Some(sch) = &s.scheduling {
        println!("scheduling   {}", sch.text());
    }
    if let Some(h) = &s.handover {
        println!("hand-over    {}", h.text());
    }
    if let Some(r) = &s.recording {
        let files: Vec<&str> = r.segments.iter().map(|s| s.file.as_str()).collect();
        let gap_s: f64 = r.gaps.iter().map(|g| g.unrecorded_s).sum();
        println!(
            "recording    {} segments ({}); {gap_s:.3} s of sim time between them, {} samples in no segment",
            r.segments.len(),
            files.join(", "),
            r.unrecorded_total
        );
    }
}
