//! The Rerun side of the recorder: one entity per topic field (arrays as one multi-series
//! entity), batched into columns (`send_columns`: ~30× cheaper than per-row logging), plus the 3D
//! scene (the room's floor, the true and the estimated vehicle drawn as a body with four rotors,
//! their trails, thrust arrows, the setpoint and a mission's waypoints) and the lifecycle and
//! command text logs.

use crate::worker::Worker;
use anyhow::{anyhow, Result};
use ipc_types::schema::FieldKind;
use ipc_types::*;
use rerun::{RecordingStream, TimeColumn};

/// Rows buffered per topic before a column batch is sent: every batch is a chunk per series
/// (arrow arrays, its own encoding and lz4 pass), so bigger batches cost less per row — 1000
/// rows instead of 250 cut the recorder's CPU by ~30 % (2.9 → 2.0 s user CPU per 125 s
/// lockstep flight; 4000 rows: no further gain).
const BATCH_ROWS: usize = 1000;
/// ...but a topic's rows wait at most this long (wall clock) for the live viewer: in real time
/// a 500 Hz topic sends ~100 rows per batch, a 100 Hz one 20.
const MAX_AGE: std::time::Duration = std::time::Duration::from_millis(200);
/// The 3D scene is logged every this many ticks (50 Hz).
const SCENE_EVERY: u64 = 10;
/// The trail of the true position: a point every `TRAIL_EVERY` ticks (10 Hz), the last
/// `TRAIL_POINTS` of them (60 s), re-logged as one line strip every `TRAIL_LOG_EVERY` ticks
/// (2 Hz). Re-logging a 3000-point strip at 5 Hz (180 kB/s of flight in the file) grew the
/// recorder's heap ~5 kB per second of flight; this strip is 7 kB at 2 Hz.
const TRAIL_EVERY: u64 = 50;
const TRAIL_POINTS: usize = 600;
const TRAIL_LOG_EVERY: u64 = 250;

/// Component names of arrays of a known meaning.
fn component_names(field: &str, n: usize) -> Vec<String> {
    let names: &[&str] = match (field, n) {
        ("euler", 3) | ("accel_angles", 2) | ("attitude", 2) => &["roll", "pitch", "yaw"],
        ("quaternion", 4) => &["w", "x", "y", "z"],
        (_, 2) | (_, 3) => &["x", "y", "z"],
        (_, 4) => &["1", "2", "3", "4"],
        _ => &[],
    };
    (0..n)
        .map(|i| {
            names
                .get(i)
                .map(|s| s.to_string())
                .unwrap_or_else(|| i.to_string())
        })
        .collect()
}

/// Whether a top-level field is plotted as a time series.
fn plotted(name: &str) -> bool {
    name != "header" && name != "text" && !name.starts_with("wp_")
}

struct Series {
    entity: std::sync::Arc<str>,
    /// word offset in the message and number of words
    offset: usize,
    len: usize,
    kind: FieldKind,
    values: Vec<f64>,
}

struct TopicCols {
    /// When the oldest buffered row came in.
    since: Option<std::time::Instant>,
    times: Vec<f64>,
    ticks: Vec<i64>,
    series: Vec<Series>,
}

/// One topic's column batch, for the column worker.
struct ColumnJob {
    times: Vec<f64>,
    ticks: Vec<i64>,
    /// (entity, components per row, values row-major)
    series: Vec<(std::sync::Arc<str>, usize, Vec<f64>)>,
}

/// Builds and sends the column batches on a thread of its own ([`Worker`]), so that the
/// recorder's main thread, whose acknowledgements the lockstep plant waits for, does no arrow
/// or chunk work (a batch of a 500 Hz topic is ~1 ms of it, and all of them fill up at the same
/// tick). With the MCAP writer on its thread too (`mcap_worker.rs`, the larger share of the
/// hold-ups) the plant was held up 0.12–0.16 s instead of 0.30–0.51 s per 125 s flight.
fn column_worker(rec: RecordingStream) -> Result<Worker<ColumnJob>> {
    Worker::start(
        "rrd-columns",
        // the ~10 topics of 500 Hz fill their batches at the same tick
        16,
        move |rx: crossbeam_channel::Receiver<ColumnJob>| {
            let mut sent = 0u64;
            for job in rx {
                for (entity, len, values) in job.series {
                    let idx = [
                        TimeColumn::new_duration_secs("sim_time", job.times.iter().copied()),
                        TimeColumn::new_sequence("tick", job.ticks.iter().copied()),
                    ];
                    let col = rerun::Scalars::new(values)
                        .columns(std::iter::repeat_n(len, job.times.len()))
                        .map_err(|e| anyhow!("{entity}: {e}"))?;
                    rec.send_columns(&*entity, idx, col)
                        .map_err(|e| anyhow!("{entity}: {e}"))?;
                    sent += 1;
                }
            }
            Ok(sent)
        },
    )
}

pub struct RrdOut {
    pub rec: RecordingStream,
    /// Column buffers per topic, indexed like [`TOPICS`].
    topics: Vec<TopicCols>,
    columns: Worker<ColumnJob>,
    trajectory: std::collections::VecDeque<[f32; 3]>,
    /// The trail of the estimated position, as `trajectory`.
    estimated: std::collections::VecDeque<[f32; 3]>,
    estimate: Option<(AttitudeEst, Option<HeightEst>)>,
    last_motor: Option<MotorPwm>,
    /// The newest setpoint, and the mission last drawn (length and first waypoint's x).
    setpoint: Option<Setpoint>,
    mission_drawn: Option<(u64, u64, [u64; 2])>,
    pub rows: u64,
}

/// The entity of a topic: `quad/attitude` → `topics/attitude`.
pub fn topic_entity(topic: &str) -> String {
    format!("topics/{}", topic.trim_start_matches("quad/"))
}

impl RrdOut {
    pub fn new(rec: RecordingStream, room: [f64; 3]) -> Result<RrdOut> {
        let mut topics = Vec::new();
        for t in TOPICS.iter() {
            let mut series = Vec::new();
            let mut offset = 0;
            for (name, kind, _) in top_level_fields(t) {
                let len = kind.words();
                // the header is the timeline; packed text is not a number to plot; a mission's
                // waypoints are drawn in the room, not plotted
                if plotted(&name) {
                    series.push(Series {
                        entity: format!("{}/{}", topic_entity(t.name), name).into(),
                        offset,
                        len,
                        kind,
                        values: Vec::new(),
                    });
                }
                offset += len;
            }
            topics.push(TopicCols {
                since: None,
                times: Vec::new(),
                ticks: Vec::new(),
                series,
            });
        }
        let out = RrdOut {
            columns: column_worker(rec.clone())?,
            rec,
            topics,
            trajectory: std::collections::VecDeque::with_capacity(TRAIL_POINTS + 1),
            estimated: std::collections::VecDeque::with_capacity(TRAIL_POINTS + 1),
            estimate: None,
            setpoint: None,
            mission_drawn: None,
            last_motor: None,
            rows: 0,
        };
        out.static_scene(room)?;
        Ok(out)
    }

    fn static_scene(&self, room: [f64; 3]) -> Result<()> {
        let r = &self.rec;
        r.log_static("world", &rerun::ViewCoordinates::RIGHT_HAND_Z_UP())
            .map_err(|e| anyhow!("{e}"))?;
        // the room: its floor's outline and the wall corners' foot (the whole box would frame
        // the default camera on the empty room instead of the flight)
        let (hx, hy) = ((room[0] / 2.0) as f32, (room[1] / 2.0) as f32);
        let floor = [
            [hx, hy, 0.0],
            [-hx, hy, 0.0],
            [-hx, -hy, 0.0],
            [hx, -hy, 0.0],
            [hx, hy, 0.0],
        ];
        r.log_static(
            "world/room",
            &rerun::LineStrips3D::new([floor]).with_colors([rerun::Color::from_rgb(120, 120, 120)]),
        )
        .map_err(|e| anyhow!("{e}"))?;
        // the vehicles: a body with four rotors, drawn 3× the size of the reference vehicle so
        // that its attitude shows in a room-sized view; the true one solid, the estimate faint
        for (e, alpha) in [
            ("world/vehicle/body", 255u8),
            ("world/estimate/body", 110u8),
        ] {
            let (arm, rotor) = (0.1f32, 0.045f32);
            let tips: Vec<[f32; 2]> = [(1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0)]
                .iter()
                .map(|(x, y)| [x * arm, y * arm])
                .collect();
            let mut strips: Vec<Vec<[f32; 3]>> = vec![
                vec![[tips[0][0], tips[0][1], 0.0], [tips[2][0], tips[2][1], 0.0]],
                vec![[tips[1][0], tips[1][1], 0.0], [tips[3][0], tips[3][1], 0.0]],
            ];
            for t in &tips {
                strips.push(
                    (0..=24)
                        .map(|i| {
                            let a = i as f32 / 24.0 * std::f32::consts::TAU;
                            [t[0] + rotor * a.cos(), t[1] + rotor * a.sin(), 0.01]
                        })
                        .collect(),
                );
            }
            // front rotors red, back ones grey: the heading
            let c = |r: u8, g: u8, b: u8| rerun::Color::from_unmultiplied_rgba(r, g, b, alpha);
            let colours = [
                c(60, 60, 60),
                c(60, 60, 60),
                c(220, 40, 40),
                c(220, 40, 40),
                c(90, 90, 90),
                c(90, 90, 90),
            ];
            r.log_static(
                e,
                &rerun::LineStrips3D::new(strips)
                    .with_colors(colours)
                    .with_radii([rerun::Radius::new_ui_points(2.0)]),
            )
            .map_err(|e| anyhow!("{e}"))?;
        }
        // body axes (x red, y green, z blue) under the true and the estimated pose
        for (e, alpha) in [
            ("world/vehicle/axes", 255u8),
            ("world/estimate/axes", 120u8),
        ] {
            r.log_static(
                e,
                &rerun::Arrows3D::from_vectors([
                    [0.15f32, 0.0, 0.0],
                    [0.0, 0.15, 0.0],
                    [0.0, 0.0, 0.15],
                ])
                .with_colors([
                    rerun::Color::from_unmultiplied_rgba(230, 40, 40, alpha),
                    rerun::Color::from_unmultiplied_rgba(40, 200, 40, alpha),
                    rerun::Color::from_unmultiplied_rgba(40, 80, 230, alpha),
                ]),
            )
            .map_err(|e| anyhow!("{e}"))?;
        }
        // names of the array components, once
        for t in TOPICS.iter() {
            for (name, kind, _) in top_level_fields(t) {
                let n = kind.words();
                if !plotted(&name) || n < 2 {
                    continue;
                }
                r.log_static(
                    format!("{}/{}", topic_entity(t.name), name),
                    &rerun::SeriesLines::new().with_names(component_names(&name, n)),
                )
                .map_err(|e| anyhow!("{e}"))?;
            }
        }
        Ok(())
    }

    /// Adds one message's fields to its topic's columns.
    pub fn add<T: Message>(&mut self, m: &T) -> Result<()> {
        let bytes = recording::as_bytes(m);
        let word = |i: usize| u64::from_le_bytes(bytes[i * 8..i * 8 + 8].try_into().unwrap());
        let h = m.header();
        let index = topic_index(T::TOPIC);
        let cols = &mut self.topics[index];
        if cols.since.is_none() {
            cols.since = Some(std::time::Instant::now());
        }
        cols.times.push(h.sim_time_ns as f64 * 1e-9);
        cols.ticks.push(h.tick as i64);
        for s in cols.series.iter_mut() {
            for i in s.offset..s.offset + s.len {
                let w = word(i);
                let v = match s.kind {
                    FieldKind::U64 | FieldKind::U64Array(_) => w as f64,
                    FieldKind::I64 | FieldKind::I64Array(_) => w as i64 as f64,
                    _ => f64::from_bits(w),
                };
                s.values.push(v);
            }
        }
        self.rows += 1;
        if cols.times.len() >= BATCH_ROWS {
            self.flush_topic(index)?;
        }
        Ok(())
    }

    fn flush_topic(&mut self, index: usize) -> Result<()> {
        let cols = &mut self.topics[index];
        cols.since = None;
        if cols.times.is_empty() {
            return Ok(());
        }
        let job = ColumnJob {
            times: std::mem::replace(&mut cols.times, Vec::with_capacity(BATCH_ROWS)),
            ticks: std::mem::replace(&mut cols.ticks, Vec::with_capacity(BATCH_ROWS)),
            series: cols
                .series
                .iter_mut()
                .map(|s| {
                    let values =
                        std::mem::replace(&mut s.values, Vec::with_capacity(BATCH_ROWS * s.len));
                    (s.entity.clone(), s.len, values)
                })
                .collect(),
        };
        self.columns.send(job)
    }

    /// Sends the topics whose oldest buffered row waited [`MAX_AGE`] (called after each drain).
    pub fn flush_stale(&mut self, now: std::time::Instant) -> Result<()> {
        for i in 0..self.topics.len() {
            if self.topics[i]
                .since
                .is_some_and(|t| now.duration_since(t) >= MAX_AGE)
            {
                self.flush_topic(i)?;
            }
        }
        Ok(())
    }

    /// Sends every buffered row and waits until the worker has handed them all to Rerun.
    pub fn flush_all(&mut self) -> Result<()> {
        for i in 0..self.topics.len() {
            self.flush_topic(i)?;
        }
        self.columns.finish().map(|_| ())
    }

    fn at(&self, h: &Header) {
        self.rec
            .set_duration_secs("sim_time", h.sim_time_ns as f64 * 1e-9);
        self.rec.set_time_sequence("tick", h.tick as i64);
    }

    pub fn estimate(&mut self, a: &AttitudeEst, h: Option<&HeightEst>) {
        let prev = self.estimate.and_then(|e| e.1);
        self.estimate = Some((*a, h.copied().or(prev)));
    }

    pub fn motor(&mut self, m: &MotorPwm) {
        self.last_motor = Some(*m);
    }

    pub fn setpoint(&mut self, s: &Setpoint) {
        self.setpoint = Some(*s);
    }

    /// Where the commander puts the vehicle (the setpoint, and its target while one is set),
    /// and a mission's waypoints whenever the mission changes.
    fn guidance(&mut self, sp: &Setpoint) -> Result<()> {
        let at = |p: [f64; 3]| [p[0] as f32, p[1] as f32, p[2] as f32];
        let here = at([sp.position[0], sp.position[1], sp.height]);
        let mut points = vec![here];
        let mut colours = vec![rerun::Color::from_rgb(40, 200, 40)];
        let flying = matches!(sp.phase, phase::TAKE_OFF | phase::HOVER);
        if flying && at(sp.target) != here {
            points.push(at(sp.target));
            colours.push(rerun::Color::from_rgb(40, 120, 40));
        }
        self.rec
            .log(
                "world/setpoint",
                &rerun::Points3D::new(points)
                    .with_colors(colours)
                    .with_radii([rerun::Radius::new_ui_points(6.0)]),
            )
            .map_err(|e| anyhow!("{e}"))?;
        let n = (sp.mission_len as usize).min(MAX_WAYPOINTS);
        let key = (
            sp.mission_len,
            sp.last_command,
            [sp.wp_x[0].to_bits(), sp.wp_y[0].to_bits()],
        );
        if self.mission_drawn != Some(key) {
            self.mission_drawn = Some(key);
            let wps: Vec<[f32; 3]> = (0..n)
                .map(|i| at([sp.wp_x[i], sp.wp_y[i], sp.wp_z[i]]))
                .collect();
            let labels: Vec<String> = (1..=n).map(|i| i.to_string()).collect();
            self.rec
                .log(
                    "world/waypoints",
                    &rerun::Points3D::new(wps.clone())
                        .with_labels(labels)
                        .with_colors([rerun::Color::from_rgb(200, 60, 200)])
                        .with_radii([rerun::Radius::new_ui_points(7.0)]),
                )
                .map_err(|e| anyhow!("{e}"))?;
            self.rec
                .log(
                    "world/waypoints/route",
                    &rerun::LineStrips3D::new([wps])
                        .with_colors([rerun::Color::from_unmultiplied_rgba(200, 60, 200, 120)]),
                )
                .map_err(|e| anyhow!("{e}"))?;
        }
        Ok(())
    }

    /// The 3D scene at a truth sample.
    pub fn scene(&mut self, t: &Truth) -> Result<()> {
        if t.header.tick % SCENE_EVERY != 0 {
            return Ok(());
        }
        self.at(&t.header);
        let q = t.quaternion;
        let p = t.position.map(|v| v as f32);
        let rot =
            rerun::Quaternion::from_xyzw([q[1] as f32, q[2] as f32, q[3] as f32, q[0] as f32]);
        self.rec
            .log(
                "world/vehicle",
                &rerun::Transform3D::from_translation_rotation(p, rot),
            )
            .map_err(|e| anyhow!("{e}"))?;
        if t.header.tick % TRAIL_EVERY == 0 {
            self.trajectory.push_back(p);
            if self.trajectory.len() > TRAIL_POINTS {
                self.trajectory.pop_front();
            }
        }
        if t.header.tick % TRAIL_EVERY == 0 {
            if let Some((_, Some(h))) = self.estimate {
                let p = [h.position[0] as f32, h.position[1] as f32, h.height as f32];
                self.estimated.push_back(p);
                if self.estimated.len() > TRAIL_POINTS {
                    self.estimated.pop_front();
                }
            }
        }
        if t.header.tick % TRAIL_LOG_EVERY == 0 {
            self.rec
                .log(
                    "world/trajectory",
                    &rerun::LineStrips3D::new([self.trajectory.iter().copied()])
                        .with_colors([rerun::Color::from_rgb(255, 170, 0)]),
                )
                .map_err(|e| anyhow!("{e}"))?;
            self.rec
                .log(
                    "world/estimated_trajectory",
                    &rerun::LineStrips3D::new([self.estimated.iter().copied()])
                        .with_colors([rerun::Color::from_rgb(60, 120, 230)]),
                )
                .map_err(|e| anyhow!("{e}"))?;
        }
        if let Some(sp) = self.setpoint {
            self.guidance(&sp)?;
        }
        if let Some(m) = self.last_motor {
            // rotor positions (x forward, y left): 1 (+,+), 2 (+,−), 3 (−,−), 4 (−,+), on the
            // drawn body
            let l = 0.1f32;
            let origins = [[l, l, 0.0], [l, -l, 0.0], [-l, -l, 0.0], [-l, l, 0.0]];
            let vectors: Vec<[f32; 3]> = (0..4)
                .map(|i| [0.0, 0.0, (m.thrust[i] * 2.0) as f32])
                .collect();
            self.rec
                .log(
                    "world/vehicle/thrust",
                    &rerun::Arrows3D::from_vectors(vectors).with_origins(origins),
                )
                .map_err(|e| anyhow!("{e}"))?;
        }
        if let Some((a, h)) = self.estimate {
            let qe = rerun::Quaternion::from_xyzw(euler_to_xyzw(a.euler));
            let pos = h
                .map(|h| [h.position[0] as f32, h.position[1] as f32, h.height as f32])
                .unwrap_or([0.0; 3]);
            self.rec
                .log(
                    "world/estimate",
                    &rerun::Transform3D::from_translation_rotation(pos, qe),
                )
                .map_err(|e| anyhow!("{e}"))?;
        }
        Ok(())
    }

    /// A command and the commander's answer, as lines of the `commands` log.
    pub fn command(&mut self, c: &Command) -> Result<()> {
        self.at(&c.header);
        let kind = command_kind::NAMES
            .get(c.kind as usize)
            .copied()
            .unwrap_or("?");
        let args = match c.kind {
            command_kind::TAKEOFF => format!(" to {:.2} m", c.target[2]),
            command_kind::GOTO => format!(
                " ({:.2}, {:.2}, {:.2})",
                c.target[0], c.target[1], c.target[2]
            ),
            command_kind::VELOCITY => format!(
                " ({:.2}, {:.2}, {:.2}) m/s for {:.1} s",
                c.velocity[0], c.velocity[1], c.velocity[2], c.duration_s
            ),
            command_kind::MISSION => format!(" of {} waypoints", c.count),
            _ => String::new(),
        };
        let text = format!("#{} {kind}{args}, from tick {}", c.id, c.apply_tick);
        self.rec
            .log("commands", &rerun::TextLog::new(text))
            .map_err(|e| anyhow!("{e}"))
    }

    pub fn command_ack(&mut self, a: &CommandAck) -> Result<()> {
        self.at(&a.header);
        let kind = command_kind::NAMES
            .get(a.kind as usize)
            .copied()
            .unwrap_or("?");
        let level = if a.accepted == 1 {
            rerun::TextLogLevel::INFO
        } else {
            rerun::TextLogLevel::WARN
        };
        self.rec
            .log(
                "commands",
                &rerun::TextLog::new(format!("#{} {kind}: {}", a.id, a.text())).with_level(level),
            )
            .map_err(|e| anyhow!("{e}"))
    }

    pub fn lifecycle(&mut self, s: &StageStatus) -> Result<()> {
        if s.event == lifecycle::HEARTBEAT {
            return Ok(());
        }
        self.at(&s.header);
        let stage = STAGES.get(s.stage as usize).copied().unwrap_or("?");
        let event = lifecycle::NAMES
            .get(s.event as usize)
            .copied()
            .unwrap_or("?");
        let text = format!(
            "{stage} {event} pid={} status={} steps={} {}",
            s.pid,
            s.status,
            s.steps,
            s.text()
        );
        let level = if s.event == lifecycle::EXIT && s.status != 0 {
            rerun::TextLogLevel::ERROR
        } else {
            rerun::TextLogLevel::INFO
        };
        self.rec
            .log("lifecycle", &rerun::TextLog::new(text).with_level(level))
            .map_err(|e| anyhow!("{e}"))?;
        Ok(())
    }
}

fn euler_to_xyzw(e: [f64; 3]) -> [f32; 4] {
    let (sr, cr) = (e[0] / 2.0).sin_cos();
    let (sp, cp) = (e[1] / 2.0).sin_cos();
    let (sy, cy) = (e[2] / 2.0).sin_cos();
    let w = cr * cp * cy + sr * sp * sy;
    let x = sr * cp * cy - cr * sp * sy;
    let y = cr * sp * cy + sr * cp * sy;
    let z = cr * cp * sy - sr * sp * cy;
    [x as f32, y as f32, z as f32, w as f32]
}

/// Top-level fields (name, kind) of a topic's message, in memory order.
fn top_level_fields(t: &TopicSpec) -> Vec<(String, FieldKind, usize)> {
    // group the flat words by their top-level field name
    let flat = (t.flat_fields)();
    let mut out: Vec<(String, FieldKind, usize)> = Vec::new();
    for (name, kind, idx) in flat {
        let top = name.split('.').next().unwrap().to_string();
        match out.last_mut() {
            Some((n, k, _)) if *n == top => {
                *k = match *k {
                    FieldKind::F64 | FieldKind::F64Array(_) => FieldKind::F64Array(k.words() + 1),
                    FieldKind::U64 | FieldKind::U64Array(_) => FieldKind::U64Array(k.words() + 1),
                    FieldKind::I64 | FieldKind::I64Array(_) => FieldKind::I64Array(k.words() + 1),
                    other => other,
                };
            }
            _ => {
                let _ = kind;
                out.push((top, kind, idx));
            }
        }
    }
    // single-word arrays stay arrays only if declared so; fine for naming
    out
}

impl RrdOut {
    pub fn current_estimate(&self) -> Option<(AttitudeEst, Option<HeightEst>)> {
        self.estimate
    }
}
