//! `recorder`: records every topic of a running pipeline to MCAP and Rerun (an .rrd file, and
//! live to a viewer), off the control path, with its own subscriber on every topic of the table.
//! It is an observer: in lockstep it acknowledges every tick, so the plant never outruns it and
//! the recording has every sample (sequence gaps are counted). `recorder convert` regenerates
//! the .rrd of a run from its MCAP.

mod mcap_worker;
mod rrd;
mod worker;
mod yielding;

use anyhow::{anyhow, Context, Result};
use clap::{Parser, Subcommand};
use ipc_types::*;
use recording::{McapOut, Pose};
use runtime::{CommonArgs, Input, Next, Runtime, Wake};
use std::any::Any;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

#[derive(Debug, Parser)]
#[command(
    name = "recorder",
    about = "Record the pipeline to MCAP and Rerun; convert MCAP to .rrd"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Record a running pipeline into DIR/run.mcap and DIR/run.rrd (segment N > 0:
    /// DIR/run.N.mcap and DIR/run.N.rrd).
    Record {
        #[command(flatten)]
        common: CommonArgs,
        /// Run folder.
        #[arg(long)]
        out: PathBuf,
        /// The segment of the run this recorder writes: 0 from the start; a recorder restarted
        /// by the supervisor writes the next one.
        #[arg(long, default_value_t = 0)]
        segment: usize,
        /// Also stream live to a running viewer (gRPC URL, e.g. rerun+http://127.0.0.1:9876/proxy),
        /// or with `spawn`, start a viewer (needs `rerun` on PATH).
        #[arg(long)]
        viewer: Option<String>,
        /// Metadata to store, key=value (seed, vehicle, ...).
        #[arg(long = "meta")]
        meta: Vec<String>,
        /// Config folder whose vehicle.toml and gains.toml are stored as metadata.
        #[arg(long, env = "QUAD_CONFIG")]
        config: Option<PathBuf>,
    },
    /// Regenerate a Rerun recording from an MCAP file, or from a run's segments (a run folder,
    /// or its run.mcap) as one run.
    Convert {
        mcap: PathBuf,
        /// Output format (only `rrd`).
        #[arg(long, default_value = "rrd")]
        to: String,
        /// Output file (default: the input with .rrd).
        #[arg(short, long)]
        output: Option<PathBuf>,
    },
}

fn main() {
    runtime::init_logging();
    let cli = Cli::parse();
    let r = match cli.cmd {
        Cmd::Record {
            common,
            out,
            segment,
            viewer,
            meta,
            config,
        } => record(
            &common,
            &Segment {
                dir: out,
                n: segment,
            },
            viewer.as_deref(),
            &meta,
            config.as_deref(),
        ),
        Cmd::Convert { mcap, to, output } => convert(&mcap, &to, output),
    };
    if let Err(e) = r {
        eprintln!("recorder: error: {e:#}");
        std::process::exit(1);
    }
}

const ROOM: [f64; 3] = [3.0, 3.0, 2.5];

/// The default layout shipped with every recording: attitude (estimate, desired, truth),
/// height, velocities, motor commands, the 3D view and the lifecycle log.
fn blueprint() -> rerun::blueprint::Blueprint {
    use rerun::blueprint::{
        Blueprint, Grid, Horizontal, Spatial3DView, TextLogView, TimePanel, TimeSeriesView,
        Vertical,
    };
    let series = |name: &str, contents: &[&str]| {
        TimeSeriesView::new(name)
            .with_origin("/topics")
            .with_contents(contents.iter().map(|c| format!("+ {c}")))
            .into()
    };
    Blueprint::new(
        Horizontal::new([
            Grid::new([
                series(
                    "roll / pitch: estimate, desired, truth",
                    &[
                        "/topics/attitude/euler/**",
                        "/topics/attitude_cmd/euler/**",
                        "/topics/truth/euler/**",
                    ],
                ),
                series(
                    "height: estimate, setpoint, truth",
                    &[
                        "/topics/height/height",
                        "/topics/setpoint/height",
                        "/topics/truth/position/**",
                    ],
                ),
                series(
                    "velocity: flow estimate, truth",
                    &[
                        "/topics/height/v_body/**",
                        "/topics/height/vz",
                        "/topics/truth/velocity/**",
                    ],
                ),
                series("motor PWM", &["/topics/motor_pwm/pwm/**"]),
            ])
            .with_grid_columns(2)
            .into(),
            Vertical::new([
                Spatial3DView::new("room").with_origin("/world").into(),
                TextLogView::new("lifecycle")
                    .with_origin("/lifecycle")
                    .into(),
                TextLogView::new("commands").with_origin("/commands").into(),
            ])
            .with_row_shares([3.0, 1.0, 1.0])
            .into(),
        ])
        .with_column_shares([3.0, 2.0]),
    )
    .with_auto_views(false)
    // following the newest data: a finished run opens on its end (the whole flight's trails),
    // a live one follows the flight
    .with_time_panel(
        TimePanel::new()
            .with_timeline("sim_time")
            .with_play_state(rerun::blueprint::components::PlayState::Following),
    )
}

/// An .rrd file sink, plus a live viewer when asked: a gRPC URL, or `spawn` to start one.
/// `footer`: end the file with rerun's footer (a manifest of every chunk). Its metadata stays in
/// memory until the file is closed, ~1.4 kB per chunk (the live recorder's memory grew 183 kB
/// per second of flight with it, 12 kB/s without), so the live recorder writes none and
/// `convert` (a finite input) does: `flightctl convert RUN.mcap` or `rerun rrd optimize`
/// gives a live recording its manifest afterwards.
fn recording_stream(
    path: &Path,
    viewer: Option<&str>,
    id: &str,
    footer: bool,
) -> Result<rerun::RecordingStream> {
    use rerun::sink::{FileSink, GrpcSink, LogSink};
    let builder = rerun::RecordingStreamBuilder::new("quadstack")
        .recording_id(id)
        .send_properties(true)
        .recording_name(id)
        .with_blueprint(blueprint());
    let options = rerun::sink::FileSinkOptions {
        write_footer: footer,
    };
    let mut sinks: Vec<Box<dyn LogSink>> = vec![Box::new(
        FileSink::with_options(path, options)
            .map_err(|e| anyhow!("cannot create {}: {e}", path.display()))?,
    )];
    if let Some(v) = viewer {
        let url = if v == "spawn" {
            let info = rerun::spawn(&rerun::SpawnOptions::default())
                .map_err(|e| anyhow!("cannot spawn a viewer (is `rerun` on PATH?): {e}"))?;
            format!("rerun+http://127.0.0.1:{}/proxy", info.port)
        } else {
            v.to_string()
        };
        let uri: rerun::external::re_uri::ProxyUri = url
            .parse()
            .map_err(|e| anyhow!("viewer URL `{url}`: {e}"))?;
        sinks.push(Box::new(GrpcSink::new(uri)));
        tracing::info!("streaming live to {url}");
    }
    let rec = builder
        .set_sinks(sinks)
        .map_err(|e| anyhow!("rerun: {e}"))?;
    rec.set_log_time_enabled(false);
    Ok(rec)
}

/// Flushes and closes the Rerun stream (`convert` writes its footer when the stream drops).
fn close(rrd: rrd::RrdOut) {
    if let Err(e) = rrd.rec.flush_blocking() {
        tracing::warn!(
            "rerun flush: {e} (the file is complete; a live viewer may have missed data)"
        );
    }
    drop(rrd);
}

/// Where every message goes.
struct Sink {
    /// The MCAP writer's thread, and the batch of this drain for it.
    mcap: Option<mcap_worker::McapWorker>,
    batch: mcap_worker::Batch,
    rrd: rrd::RrdOut,
    /// Messages per topic, indexed like [`TOPICS`].
    counts: [u64; TOPICS.len()],
    last_truth: Option<u64>,
    /// Tick of the newest motor command (the chain's last output).
    last_motor: Option<u64>,
    ended: bool,
}

impl Sink {
    fn handle<T: Message>(&mut self, m: &T) -> Result<()> {
        let index = topic_index(T::TOPIC);
        self.counts[index] += 1;
        if self.mcap.is_some() {
            self.batch
                .message(index, m.header().sim_time_ns, recording::as_bytes(m));
        }
        self.rrd.add(m)?;
        let any = m as &dyn Any;
        if let Some(t) = any.downcast_ref::<Truth>() {
            if t.events & truth_events::END != 0 {
                self.ended = true;
            }
            if self.last_truth.is_some_and(|l| l >= t.header.tick) {
                return Ok(()); // the END repeat of the last tick
            }
            self.last_truth = Some(t.header.tick);
            self.rrd.scene(t)?;
            if self.mcap.is_some() && t.header.tick % 5 == 0 {
                let time = t.header.sim_time_ns;
                let pose = Pose {
                    child: "base_link",
                    translation: t.position,
                    quaternion: t.quaternion,
                };
                self.batch.tf(time, &recording::tf_message(time, &[pose]));
            }
        } else if let Some(a) = any.downcast_ref::<AttitudeEst>() {
            self.rrd.estimate(a, None);
        } else if let Some(h) = any.downcast_ref::<HeightEst>() {
            if let Some((a, _)) = self.rrd_estimate() {
                self.rrd.estimate(&a, Some(h));
            }
        } else if let Some(mp) = any.downcast_ref::<MotorPwm>() {
            self.rrd.motor(mp);
            self.last_motor = Some(
                self.last_motor
                    .map_or(mp.header.tick, |l| l.max(mp.header.tick)),
            );
        } else if let Some(s) = any.downcast_ref::<Setpoint>() {
            self.rrd.setpoint(s);
        } else if let Some(s) = any.downcast_ref::<StageStatus>() {
            self.rrd.lifecycle(s)?;
        } else if let Some(c) = any.downcast_ref::<Command>() {
            self.rrd.command(c)?;
        } else if let Some(a) = any.downcast_ref::<CommandAck>() {
            self.rrd.command_ack(a)?;
        }
        Ok(())
    }

    /// Hands this drain's messages to the MCAP writer.
    fn send_batch(&mut self) -> Result<()> {
        if let Some(w) = self.mcap.as_mut() {
            let next = w.batch();
            w.send(std::mem::replace(&mut self.batch, next))?;
        }
        Ok(())
    }

    fn rrd_estimate(&self) -> Option<(AttitudeEst, Option<HeightEst>)> {
        self.rrd.current_estimate()
    }
}

/// A typed subscriber of one topic, drained into the sink.
trait AnyTap {
    fn drain(&self, sink: &mut Sink) -> Result<usize>;
    fn lost(&self) -> u64;
    fn wake(&self) -> &dyn Wake;
    fn topic(&self) -> &'static str;
}

/// A subscriber of one topic. Besides the sequence gaps its [`Input`] counts, it counts the
/// samples a publisher sent before the first one read here: every publisher numbers its samples
/// from 1, and the plant and stages only publish once the recorder has started, so a first
/// sample numbered n means n − 1 were overwritten unread (a recorder held up at its start; the
/// gap check, which compares a sample with the one before, cannot see them). The lifecycle
/// topic is left out: its publishers (every process) may announce START before the recorder
/// subscribes.
/// In a segment after the first, the samples before the first read are the earlier segments'
/// (the supervisor's coverage of the run counts what none holds): not counted here.
struct Tap<T: Message> {
    input: Input<T>,
    start: std::cell::RefCell<StartGaps>,
    count_start: bool,
}

impl<T: Message> Tap<T> {
    fn new(input: Input<T>, count_start: bool) -> Tap<T> {
        Tap {
            input,
            start: Default::default(),
            count_start,
        }
    }
}

/// Samples each publisher (instance id) sent before the first one read: its first sequence
/// number less one (publishers number from 1).
#[derive(Debug, Default)]
struct StartGaps {
    seen: std::collections::HashSet<u64>,
    /// The last sample's publisher: almost every sample's (one publisher per topic), no lookup.
    last: Option<u64>,
    missed: u64,
}

impl StartGaps {
    fn see(&mut self, instance: u64, seq: u64) {
        if self.last == Some(instance) {
            return;
        }
        self.last = Some(instance);
        if self.seen.insert(instance) {
            self.missed += seq.saturating_sub(1);
        }
    }
}

impl<T: Message> AnyTap for Tap<T> {
    fn drain(&self, sink: &mut Sink) -> Result<usize> {
        let mut n = 0;
        while let Some(m) = self.input.take()? {
            if self.count_start && T::TOPIC.name != STAGE_STATUS.name {
                let h = m.header();
                self.start.borrow_mut().see(h.instance_id, h.seq);
            }
            sink.handle(&m)?;
            n += 1;
        }
        Ok(n)
    }
    fn lost(&self) -> u64 {
        self.input.lost() + self.start.borrow().missed
    }
    fn wake(&self) -> &dyn Wake {
        &self.input
    }
    fn topic(&self) -> &'static str {
        T::TOPIC.name
    }
}

fn taps(rt: &Runtime, count_start: bool) -> Result<Vec<Box<dyn AnyTap>>> {
    let buf = runtime::observer_buffer();
    let mut taps: Vec<Box<dyn AnyTap>> = Vec::new();
    // every topic of the table but the observers' own acknowledgements
    macro_rules! tap_all {
        ($($t:path),*) => {
            $(
                if <$t as Message>::TOPIC.name != OBSERVER_ACK.name {
                    taps.push(Box::new(Tap::new(rt.subscriber::<$t>(buf, 0)?, count_start)));
                }
            )*
        };
    }
    ipc_types::with_message_types!(tap_all);
    // the truth last: every stage output of tick k is out before the truth of tick k + 1
    let truth = taps
        .iter()
        .position(|t| t.topic() == TRUTH.name)
        .expect("the truth is a topic");
    let t = taps.remove(truth);
    taps.push(t);
    Ok(taps)
}

fn metadata(meta: &[String], config: Option<&Path>) -> Vec<(String, BTreeMap<String, String>)> {
    let mut run = BTreeMap::new();
    for kv in meta {
        if let Some((k, v)) = kv.split_once('=') {
            run.insert(k.to_string(), v.to_string());
        }
    }
    run.insert("layout_version".into(), LAYOUT_VERSION.to_string());
    let mut layouts = BTreeMap::new();
    for t in TOPICS.iter() {
        layouts.insert(t.name.to_string(), (t.type_name)().to_string());
    }
    let mut out = vec![
        ("run".to_string(), run),
        ("message_layouts".to_string(), layouts),
    ];
    if let Some(dir) = config {
        let mut cfg = BTreeMap::new();
        for f in ["vehicle.toml", "gains.toml"] {
            if let Ok(text) = std::fs::read_to_string(dir.join(f)) {
                cfg.insert(f.to_string(), text);
            }
        }
        out.push(("config".to_string(), cfg));
    }
    out
}

/// The segment of a run a recorder writes: its folder and number.
struct Segment {
    dir: PathBuf,
    n: usize,
}

impl Segment {
    /// The segment's file `base.ext` ([`recording::segment_file`]).
    fn file(&self, base: &str, ext: &str) -> PathBuf {
        recording::segment_file(&self.dir, base, self.n, ext)
    }
}

fn record(
    common: &CommonArgs,
    seg: &Segment,
    viewer: Option<&str>,
    meta: &[String],
    config: Option<&Path>,
) -> Result<()> {
    let out = &seg.dir;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut rt = Runtime::new(Stage::Recorder, common)?;
    let taps = taps(&rt, seg.n == 0)?;
    let mut ack = rt.publisher::<ObserverAck>()?;
    // every segment's .rrd is of the same recording: the viewer shows them as one run
    let id = out
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "run".into());
    let mcap_path = seg.file("run", "mcap");
    let rec = recording_stream(&seg.file("run", "rrd"), viewer, &id, false)?;
    let mut sink = Sink {
        mcap: Some(mcap_worker::McapWorker::start(McapOut::create(
            &mcap_path,
            &metadata(meta, config),
        )?)?),
        batch: Default::default(),
        rrd: rrd::RrdOut::new(rec, ROOM)?,
        counts: [0; TOPICS.len()],
        last_truth: None,
        last_motor: None,
        ended: false,
    };
    let wakers: Vec<&dyn Wake> = taps
        .iter()
        .filter(|t| t.topic() == TRUTH.name || t.topic() == STAGE_STATUS.name)
        .map(|t| t.wake())
        .collect();
    // in lockstep only: there the plant waits for the acknowledgements; in real time it does
    // not, and lower writers only let their queues (and the heap) run deeper (the 10-minute
    // real-time soak's recorder grew 25.9 → 28.2 MB with them, over its 3 % + 1 MB bound)
    let nice = if common.clock == runtime::Clock::Lockstep {
        WRITER_NICE
    } else {
        0
    };
    // lowered only where they can be put back (raising a priority needs CAP_SYS_NICE or an
    // RLIMIT_NICE that allows nice 0): a writer starved at nice 10 would hold the recorder
    // back until the plant gives up on it
    if nice > 0 && yielding::can_renice_back(nice) {
        let n = lower_other_threads(nice);
        WRITERS_LOWERED.store(true, std::sync::atomic::Ordering::SeqCst);
        tracing::debug!("recorder: {n} writer threads at nice {nice}");
    }
    // real time: under SCHED_IDLE while it keeps up, back to normal for good once it falls
    // behind (yielding.rs)
    let watchdog = (common.clock != runtime::Clock::Lockstep)
        .then(yielding::Watchdog::start)
        .flatten();
    let mut last_ack = None;
    let mut batch = runtime::ObserverBatch::new(common.clock);
    let cpu0 = cpu_seconds();
    rt.run(&wakers, Duration::from_millis(50), |rt| {
        if let Some(w) = &watchdog {
            w.beat();
        }
        for t in &taps {
            t.drain(&mut sink)?;
        }
        sink.send_batch()?;
        sink.rrd.flush_stale(std::time::Instant::now())?;
        if let Some(k) = sink.last_truth {
            if last_ack != Some(k) {
                ack.publish(ObserverAck {
                    header: Header::at(k),
                    lost: 0,
                })?;
                last_ack = Some(k);
                rt.stepped(k);
                batch.after(k);
            }
        }
        Ok(if sink.ended {
            Next::Stop
        } else {
            Next::Continue
        })
    })?;
    // what is still in flight after the END: drain until the mixer's command of the last
    // truth tick is in (the chain's last output), for at most END_GRACE (a stage that is down)
    runtime::drain_until_complete(|| {
        if let Some(w) = &watchdog {
            w.beat();
        }
        for t in &taps {
            t.drain(&mut sink)?;
        }
        Ok(matches!((sink.last_truth, sink.last_motor), (Some(t), Some(m)) if m >= t))
    })?;
    sink.send_batch()?;
    let rt_idle = watchdog.is_some();
    let rt_idle_returned = watchdog.map(|w| w.finish());
    let lost: BTreeMap<&str, u64> = taps.iter().map(|t| (t.topic(), t.lost())).collect();
    sink.rrd.flush_all()?;
    let messages = match sink.mcap.as_mut() {
        Some(w) => w.finish()?,
        None => 0,
    };
    let report = serde_json::json!({
        "counts": TOPICS
            .iter()
            .zip(sink.counts)
            .filter(|(_, n)| *n > 0)
            .map(|(t, n)| (t.name, n))
            .collect::<BTreeMap<_, _>>(),
        "lost": lost,
        "lost_total": lost.values().sum::<u64>(),
        "mcap_messages": messages,
        "mcap_bytes": std::fs::metadata(&mcap_path).map(|m| m.len()).unwrap_or(0),
        "segment": seg.n,

        "cpu_s": cpu_seconds() - cpu0,
        // lockstep: whether the writers fell behind and were put back at nice 0
        "writers_renice": WRITERS_RENICED.load(std::sync::atomic::Ordering::SeqCst),
        // real time: whether it ran under SCHED_IDLE, and whether its watchdog put it back
        "rt_idle": rt_idle,
        "rt_idle_returned": rt_idle_returned,
        "last_tick": sink.last_truth,
    });
    close(sink.rrd);
    std::fs::write(
        seg.file("recorder", "json"),
        serde_json::to_string_pretty(&report)?,
    )?;
    Ok(())
}

/// CPU time of this process (user + system), s.
fn cpu_seconds() -> f64 {
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut ru) };
    ru.ru_utime.tv_sec as f64
        + ru.ru_utime.tv_usec as f64 * 1e-6
        + ru.ru_stime.tv_sec as f64
        + ru.ru_stime.tv_usec as f64 * 1e-6
}

/// Nice value of the writer threads (MCAP, Rerun columns, and the Rerun SDK's own batcher and
/// file writer) in lockstep. The writers compress and write behind bounded queues and can wait;
/// the main thread, whose acknowledgements the lockstep plant waits for, and the pipeline's
/// stages cannot. At nice 10 the writers yield the CPU to them.
const WRITER_NICE: i32 = 10;

/// Whether the writer threads were lowered (lockstep), and whether they were put back.
static WRITERS_LOWERED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
static WRITERS_RENICED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Called by the main thread when a hand-over to a writer waited [`worker::STARVED`]: the
/// writers, lowered to [`WRITER_NICE`] in lockstep, are starved — other work at nice 0 holds the
/// CPUs (a stack sample of a recorder beside two busy loops found its main thread waiting for
/// room in the MCAP writer's queue while the writer was in its zstd pass: RELIABILITY.md
/// finding 19). Puts every thread but the main one back at nice 0 for the rest of the run, once.
pub(crate) fn writers_starved() {
    use std::sync::atomic::Ordering::SeqCst;
    if !WRITERS_LOWERED.load(SeqCst) || WRITERS_RENICED.swap(true, SeqCst) {
        return;
    }
    let n = lower_other_threads(0);
    tracing::warn!(
        "recorder: the writers fell behind (a hand-over waited {} ms): {n} threads back at nice 0 for the rest of the run",
        worker::STARVED.as_millis()
    );
}

/// Lowers every thread of this process but the calling (main) one to `nice`; returns how many.
fn lower_other_threads(nice: i32) -> usize {
    let me = unsafe { libc::syscall(libc::SYS_gettid) } as i32;
    yielding::threads()
        .into_iter()
        .filter(|&tid| {
            tid != me
                && unsafe { libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, nice) } == 0
        })
        .count()
}

fn convert(input: &Path, to: &str, output: Option<PathBuf>) -> Result<()> {
    if to != "rrd" {
        anyhow::bail!("unknown output format `{to}` (rrd)");
    }
    // a run's segments are one run: one .rrd of all of them, by default the first's name
    let first = recording::segments(input)
        .into_iter()
        .next()
        .unwrap_or_else(|| input.to_path_buf());
    let output = output.unwrap_or_else(|| first.with_extension("rrd"));
    let read = recording::read_run(input)?;
    if let Some(e) = &read.error {
        eprintln!("recorder: warning: {e}; converting what was readable");
    }
    let id = first
        .parent()
        .and_then(|p| p.file_name())
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "run".into());
    let rec = recording_stream(&output, None, &id, true)?;
    let mut sink = Sink {
        mcap: None,
        batch: Default::default(),
        rrd: rrd::RrdOut::new(rec, ROOM)?,
        counts: [0; TOPICS.len()],
        last_truth: None,
        last_motor: None,
        ended: false,
    };
    // a damaged file may hold records that read but do not decode: skip them, say how many
    let mut undecodable = 0usize;
    let mut first: Option<String> = None;
    for m in &read.messages {
        if let Err(e) = dispatch(&mut sink, m)? {
            undecodable += 1;
            first.get_or_insert_with(|| format!("{e:#}"));
        }
    }
    if let Some(e) = first {
        eprintln!(
            "recorder: warning: {}: {undecodable} messages could not be decoded and were skipped (first: {e}); converting what was readable",
            input.display()
        );
    }
    sink.rrd.flush_all()?;
    close(sink.rrd);
    println!(
        "{} messages → {}",
        read.messages.len() - undecodable,
        output.display()
    );
    Ok(())
}

/// Logs one recorded message; the inner error is a message that does not decode (the outer
/// one, a failure to write).
fn dispatch(sink: &mut Sink, m: &recording::Recorded) -> Result<Result<()>> {
    fn go<T: Message>(sink: &mut Sink, data: &[u8]) -> Result<Result<()>> {
        match recording::decode::<T>(data) {
            Ok(msg) => sink.handle(&msg).map(Ok),
            Err(e) => Ok(Err(e)),
        }
    }
    let d = &m.data;
    macro_rules! by_topic {
        ($($t:path),*) => {
            $(
                if m.topic == <$t as Message>::TOPIC.name {
                    return go::<$t>(sink, d);
                }
            )*
        };
    }
    ipc_types::with_message_types!(by_topic);
    Ok(Ok(())) // /tf: derived from the truth
}

#[cfg(test)]
mod tests {
    use super::StartGaps;

    #[test]
    fn samples_before_the_first_read_count_per_publisher() {
        let mut g = StartGaps::default();
        // read from the first sample on: nothing missed
        g.see(7, 1);
        g.see(7, 2);
        assert_eq!(g.missed, 0);
        // a second publisher (a restarted or swapped-in instance) read from its 4th sample
        g.see(9, 4);
        assert_eq!(g.missed, 3);
        // later samples of a known publisher are the gap check's business, not this one's
        g.see(9, 10);
        g.see(7, 50);
        g.see(9, 11);
        assert_eq!(g.missed, 3);
        // a third one, after the others
        g.see(11, 2);
        assert_eq!(g.missed, 4);
    }
}
