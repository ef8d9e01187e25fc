//! A run's samples, per topic, and the figures computed from them (RMS errors against truth,
//! hover duration, events). Filled by the harness directly, or by the monitor from the topics.

use crate::harness::TickOut;
use ipc_types::*;
use plant::Frame;
use serde::Serialize;
use std::collections::VecDeque;

#[derive(Debug, Default, Clone)]
pub struct Trace {
    pub truth: Vec<Truth>,
    pub attitude: Vec<AttitudeEst>,
    pub height: Vec<HeightEst>,
    pub setpoint: Vec<Setpoint>,
    pub attitude_cmd: Vec<AttitudeCmd>,
    pub motor: Vec<MotorPwm>,
}

/// Half-width of the band around the commanded height in which the hover counts, m.
pub const HOVER_BAND_M: f64 = 0.15;
/// Out of the band this long in the hover phase is a failed flight, s.
pub const OUT_OF_BAND_FAIL_S: f64 = 5.0;

/// When and why a flight failed.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Failure {
    /// Sim time at which the failure began, s.
    pub time_s: f64,
    /// `collision` (wall or ceiling), `crash` (hard touchdown or tip-over) or `off_height`
    /// (out of the hover band for [`OUT_OF_BAND_FAIL_S`]).
    pub reason: String,
}

#[derive(Debug, Default, Clone, Serialize, PartialEq)]
pub struct Metrics {
    pub ticks: u64,
    pub sim_time_s: f64,
    /// Time in the HOVER phase, airborne and within [`HOVER_BAND_M`] of the commanded height, s.
    pub hover_s: f64,
    /// Time in the HOVER phase, airborne, wherever the height, s.
    pub hover_phase_s: f64,
    /// The band of `hover_s` around the commanded height, m.
    pub hover_band_m: f64,
    /// How the flight ended: `landed` (the mission's landing), `low_battery` or `flow_lost`
    /// (a landing the commander decided on), `collision`, `crash`, or `not_landed`.
    pub end_reason: String,
    /// The first failure, if the flight failed.
    pub failure: Option<Failure>,
    /// Time from take-off to the end of the run or the first collision/crash, s.
    pub airborne_s: f64,
    pub collision: bool,
    pub crash: bool,
    pub impact_speed: f64,
    pub landed: bool,
    /// Largest true tilt while airborne, deg.
    pub max_tilt_deg: f64,
    /// Largest true horizontal distance from the start, m.
    pub max_horizontal_m: f64,
    /// True horizontal distance from the start at the end of the hover phase, m.
    pub final_horizontal_m: f64,
    /// The take-off's horizontal drift: the largest true horizontal distance from the lift-off
    /// point between lift-off and the first tick within [`HOVER_BAND_M`] of the commanded
    /// height (the end of the run if it never got there), m.
    pub takeoff_drift_m: f64,
    /// From lift-off to that tick, s (none if the vehicle never got within the band).
    pub takeoff_climb_s: Option<f64>,
    /// RMS errors during HOVER (airborne).
    pub rms_roll_deg: f64,
    pub rms_pitch_deg: f64,
    pub rms_yaw_deg: f64,
    pub rms_height_m: f64,
    pub rms_vz_m_s: f64,
    pub rms_vxy_m_s: f64,
    pub rms_position_m: f64,
    /// RMS of (true height − setpoint) during HOVER, m.
    pub rms_height_tracking_m: f64,
    pub range_rejected: u64,
    pub flow_rejected: u64,
    pub pwm_clamped: u64,
}

impl Trace {
    pub fn push_tick(&mut self, f: &Frame, o: &TickOut) {
        self.truth.push(f.truth);
        self.attitude.push(o.attitude);
        if let Some(h) = o.height {
            self.height.push(h);
        }
        self.setpoint.push(o.control.setpoint);
        self.attitude_cmd.push(o.control.attitude_cmd);
        self.motor.push(o.pwm);
    }

    pub fn metrics(&self) -> Metrics {
        let mut o = Online::default();
        for a in &self.attitude {
            o.attitude(a);
        }
        for h in &self.height {
            o.height(h);
        }
        for sp in &self.setpoint {
            o.setpoint(sp);
        }
        for m in &self.motor {
            o.motor(m);
        }
        for t in &self.truth {
            o.truth(t);
        }
        o.finish()
    }
}

/// A truth sample as stored in truth.bin: the message layout with the transport fields
/// `instance_id` and `seq` zeroed (bit-exact comparison of runs).
pub fn truth_record(t: &Truth) -> Vec<u8> {
    let mut t = *t;
    t.header.instance_id = 0;
    t.header.seq = 0;
    as_bytes(&t).to_vec()
}

/// Samples by tick, in tick order: a map whose keys nearly always arrive in order (a restarted
/// stage repeats a few ticks), so an ordered deque beats a `BTreeMap` (which was ~5 % of the
/// in-process harness's time). Inserting an existing tick replaces its sample.
#[derive(Debug)]
struct TickMap<T>(VecDeque<(u64, T)>);

impl<T> Default for TickMap<T> {
    fn default() -> Self {
        TickMap(VecDeque::new())
    }
}

impl<T> TickMap<T> {
    fn insert(&mut self, tick: u64, v: T) {
        match self.0.back() {
            Some((last, _)) if *last >= tick => {
                match self.0.binary_search_by_key(&tick, |(k, _)| *k) {
                    Ok(i) => self.0[i].1 = v,
                    Err(i) => self.0.insert(i, (tick, v)),
                }
            }
            _ => self.0.push_back((tick, v)),
        }
    }
    fn get(&self, tick: u64) -> Option<&T> {
        // the wanted tick is nearly always the oldest one kept
        match self.0.front() {
            Some((k, v)) if *k == tick => Some(v),
            _ => self
                .0
                .binary_search_by_key(&tick, |(k, _)| *k)
                .ok()
                .map(|i| &self.0[i].1),
        }
    }
    /// Drops every sample of a tick ≤ `tick`.
    fn drop_upto(&mut self, tick: u64) {
        while self.0.front().is_some_and(|(k, _)| *k <= tick) {
            self.0.pop_front();
        }
    }
}

/// The run's metrics computed as the samples arrive, in bounded memory (the monitor of a
/// multi-process run, however long it flies). Truth samples are scored [`Online::LAG`] ticks
/// after they arrive, when the estimates and setpoints of their tick are in (a restarted stage
/// catches up from topic history, at most 128 ticks late); estimates older than the scored
/// tick are then dropped.
#[derive(Debug, Default)]
pub struct Online {
    truth: VecDeque<Truth>,
    attitude: TickMap<AttitudeEst>,
    setpoint: TickMap<Setpoint>,
    heights: VecDeque<HeightEst>,
    last_height: Option<HeightEst>,
    newest_height: Option<HeightEst>,
    newest_motor: Option<MotorPwm>,
    newest_truth_tick: Option<u64>,
    m: Metrics,
    start: Option<[f64; 3]>,
    sq: [f64; 8],
    n: usize,
    takeoff: Option<u64>,
    /// Where the vehicle lifted off, and the tick it first reached the commanded height.
    liftoff_xy: Option<[f64; 2]>,
    climbed: Option<u64>,
    end_tick: u64,
    min_tilt_cos: Option<f64>,
    /// Every tick's estimates and setpoint come before its truth ([`Online::in_order`]).
    in_order: bool,
    /// Hover-phase ticks (airborne) within the band, and since when the vehicle has been out
    /// of it.
    in_band_ticks: u64,
    out_of_band_since: Option<u64>,
    /// The newest landing reason of the commander.
    land_reason: u64,
}

impl Online {
    /// Ticks between a truth sample's arrival and its scoring.
    pub const LAG: u64 = 256;

    /// A scorer for samples that arrive in pipeline order, every tick's estimates, height and
    /// setpoint before its truth (the in-process harness): a truth sample is scored as it
    /// arrives instead of [`Online::LAG`] ticks later (the same metrics, without keeping 256
    /// truth samples in flight).
    pub fn in_order() -> Online {
        Online {
            in_order: true,
            ..Default::default()
        }
    }

    pub fn attitude(&mut self, a: &AttitudeEst) {
        self.attitude.insert(a.header.tick, *a);
    }
    pub fn setpoint(&mut self, sp: &Setpoint) {
        self.setpoint.insert(sp.header.tick, *sp);
    }
    pub fn height(&mut self, h: &HeightEst) {
        if self
            .heights
            .back()
            .is_none_or(|b| b.header.tick < h.header.tick)
        {
            self.heights.push_back(*h);
        }
        self.newest_height = Some(*h);
    }
    pub fn motor(&mut self, m: &MotorPwm) {
        self.newest_motor = Some(*m);
    }
    /// A truth sample; returns false for a repeat of an earlier tick (not scored).
    pub fn truth(&mut self, t: &Truth) -> bool {
        if self.newest_truth_tick.is_some_and(|n| t.header.tick <= n) {
            return false;
        }
        self.newest_truth_tick = Some(t.header.tick);
        if self.in_order && self.truth.is_empty() {
            self.score_and_drop(t);
            return true;
        }
        self.truth.push_back(*t);
        if let Some(upto) = t.header.tick.checked_sub(Self::LAG) {
            self.score_upto(upto);
        }
        true
    }
    /// Truth samples taken in.
    pub fn ticks(&self) -> u64 {
        self.m.ticks + self.truth.len() as u64
    }

    fn score_upto(&mut self, upto: u64) {
        while self.truth.front().is_some_and(|t| t.header.tick <= upto) {
            let t = self.truth.pop_front().unwrap();
            self.score_and_drop(&t);
        }
    }

    /// Scores one truth sample, then drops the estimates and setpoints up to its tick.
    fn score_and_drop(&mut self, t: &Truth) {
        self.score(t);
        self.attitude.drop_upto(t.header.tick);
        self.setpoint.drop_upto(t.header.tick);
    }

    fn score(&mut self, t: &Truth) {
        let m = &mut self.m;
        m.ticks += 1;
        m.sim_time_s = t.header.sim_time_ns as f64 * 1e-9;
        let start = *self.start.get_or_insert(t.position);
        while self
            .heights
            .front()
            .is_some_and(|h| h.header.tick <= t.header.tick)
        {
            self.last_height = self.heights.pop_front();
        }
        self.end_tick = t.header.tick;
        let now_s = m.sim_time_s;
        if t.events & truth_events::COLLISION != 0 {
            m.collision = true;
            m.impact_speed = t.impact_speed;
            m.failure.get_or_insert(Failure {
                time_s: now_s,
                reason: "collision".into(),
            });
        }
        if t.events & truth_events::CRASH != 0 {
            m.crash = true;
            m.impact_speed = t.impact_speed;
            m.failure.get_or_insert(Failure {
                time_s: now_s,
                reason: "crash".into(),
            });
        }
        if t.on_ground == 0 && self.takeoff.is_none() {
            self.takeoff = Some(t.header.tick);
            self.liftoff_xy = Some([t.position[0], t.position[1]]);
        }
        if let (Some(p0), None) = (self.liftoff_xy, self.climbed) {
            let d = ((t.position[0] - p0[0]).powi(2) + (t.position[1] - p0[1]).powi(2)).sqrt();
            m.takeoff_drift_m = m.takeoff_drift_m.max(d);
        }
        let dxy = ((t.position[0] - start[0]).powi(2) + (t.position[1] - start[1]).powi(2)).sqrt();
        m.max_horizontal_m = m.max_horizontal_m.max(dxy);
        if t.on_ground == 0 {
            // cos(tilt) = R₃₃ = w² − x² − y² + z² (= cos roll · cos pitch); the largest tilt is
            // the smallest cosine, turned into degrees once, in `finish`
            let [w, x, y, z] = t.quaternion;
            let cos_tilt = w * w - x * x - y * y + z * z;
            self.min_tilt_cos = Some(self.min_tilt_cos.map_or(cos_tilt, |c| c.min(cos_tilt)));
        }
        let (Some(a), Some(sp)) = (
            self.attitude.get(t.header.tick),
            self.setpoint.get(t.header.tick),
        ) else {
            return;
        };
        if sp.phase == phase::LANDED {
            m.landed = true;
        }
        if self.climbed.is_none()
            && t.on_ground == 0
            && matches!(sp.phase, phase::TAKE_OFF | phase::HOVER)
            && (t.position[2] - sp.target[2]).abs() <= HOVER_BAND_M
        {
            self.climbed = Some(t.header.tick);
        }
        if matches!(sp.phase, phase::LAND | phase::LANDED) {
            self.land_reason = sp.land_reason;
        }
        if sp.phase != phase::HOVER {
            self.out_of_band_since = None;
            return;
        }
        // in the hover phase: within the band of the commanded height, or out of it (on the
        // floor counts as out: a vehicle that never lifted off did not hover)
        let in_band = t.on_ground == 0 && (t.position[2] - sp.height).abs() <= HOVER_BAND_M;
        if in_band {
            self.out_of_band_since = None;
        } else {
            let since = *self.out_of_band_since.get_or_insert(t.header.tick);
            let out_s = (t.header.tick - since) as f64 * TICK_S;
            if out_s >= OUT_OF_BAND_FAIL_S && m.failure.is_none() {
                m.failure = Some(Failure {
                    time_s: since as f64 * TICK_S,
                    reason: "off_height".into(),
                });
            }
        }
        if t.on_ground == 1 {
            return;
        }
        self.in_band_ticks += in_band as u64;
        m.final_horizontal_m = dxy;
        self.n += 1;
        let wrap = |x: f64| {
            (x + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
        };
        let sq = &mut self.sq;
        sq[0] += (a.euler[0] - t.euler[0]).powi(2);
        sq[1] += (a.euler[1] - t.euler[1]).powi(2);
        sq[2] += wrap(a.euler[2] - t.euler[2]).powi(2);
        sq[7] += (t.position[2] - sp.height).powi(2);
        if let Some(h) = &self.last_height {
            sq[3] += (h.height - t.position[2]).powi(2);
            sq[4] += (h.vz - t.velocity[2]).powi(2);
            let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                t.quaternion[0],
                t.quaternion[1],
                t.quaternion[2],
                t.quaternion[3],
            ));
            let vb = q.inverse_transform_vector(&nalgebra::Vector3::from(t.velocity));
            sq[5] += (h.v_body[0] - vb.x).powi(2) + (h.v_body[1] - vb.y).powi(2);
            sq[6] += (h.position[0] - (t.position[0] - start[0])).powi(2)
                + (h.position[1] - (t.position[1] - start[1])).powi(2);
        }
    }

    /// Scores what is left and returns the metrics.
    pub fn finish(mut self) -> Metrics {
        self.score_upto(u64::MAX);
        let n = self.n;
        let mut m = self.m;
        if let Some(c) = self.min_tilt_cos {
            m.max_tilt_deg = c.clamp(-1.0, 1.0).acos().to_degrees();
        }
        let hover_ticks = n as f64;
        m.hover_s = self.in_band_ticks as f64 * TICK_S;
        m.hover_phase_s = hover_ticks * TICK_S;
        m.hover_band_m = HOVER_BAND_M;
        m.end_reason = if m.collision {
            "collision".into()
        } else if m.crash {
            "crash".into()
        } else if m.landed {
            match self.land_reason {
                land_reason::MISSION => "landed".to_string(),
                r => land_reason::NAMES
                    .get(r as usize)
                    .map_or_else(|| format!("landing reason {r}"), |s| s.to_string()),
            }
        } else {
            "not_landed".into()
        };
        m.airborne_s = self
            .takeoff
            .map(|t0| (self.end_tick - t0) as f64 * TICK_S)
            .unwrap_or(0.0);
        m.takeoff_climb_s = match (self.takeoff, self.climbed) {
            (Some(t0), Some(t1)) => Some((t1 - t0) as f64 * TICK_S),
            _ => None,
        };
        let rms = |s: f64| if n > 0 { (s / hover_ticks).sqrt() } else { 0.0 };
        let sq = self.sq;
        m.rms_roll_deg = rms(sq[0]).to_degrees();
        m.rms_pitch_deg = rms(sq[1]).to_degrees();
        m.rms_yaw_deg = rms(sq[2]).to_degrees();
        m.rms_height_m = rms(sq[3]);
        m.rms_vz_m_s = rms(sq[4]);
        m.rms_vxy_m_s = rms(sq[5]);
        m.rms_position_m = rms(sq[6]);
        m.rms_height_tracking_m = rms(sq[7]);
        if let Some(h) = self.newest_height {
            m.range_rejected = h.range_rejected;
            m.flow_rejected = h.flow_rejected;
        }
        m.pwm_clamped = self.newest_motor.map(|p| p.clamped).unwrap_or(0);
        m
    }
}

pub use ipc_types::as_bytes;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::harness::{fly, RunSpec};
    use plant::{PlantOptions, Rig};
    use quad_config::StackConfig;

    #[test]
    fn tick_map_keeps_tick_order_and_replaces_repeats() {
        let mut m = TickMap::default();
        for (t, v) in [(5, 'a'), (6, 'b'), (8, 'c'), (7, 'd'), (6, 'e'), (2, 'f')] {
            m.insert(t, v);
        }
        let keys: Vec<u64> = m.0.iter().map(|(k, _)| *k).collect();
        assert_eq!(keys, [2, 5, 6, 7, 8]);
        assert_eq!(m.get(6), Some(&'e'));
        assert_eq!(m.get(2), Some(&'f'));
        assert_eq!(m.get(3), None);
        m.drop_upto(6);
        assert_eq!(m.get(6), None);
        assert_eq!(m.get(7), Some(&'d'));
        m.drop_upto(u64::MAX);
        assert!(m.0.is_empty());
    }

    /// A 6 s hover.
    fn spec() -> RunSpec {
        let config = StackConfig::load_dir(&StackConfig::default_dir())
            .unwrap()
            .with_overrides(&["mission.hover_s=6".to_string()])
            .unwrap();
        RunSpec {
            profile: plant::Profile::named("course").unwrap(),
            options: PlantOptions {
                seed: 3,
                noise: true,
                rig: Rig::Free,
            },
            config,
            max_ticks: 40_000,
        }
    }

    /// The 6 s hover flown in-process, with every tick's samples.
    fn flown() -> Trace {
        fly(&spec(), |_, _| {})
    }

    #[test]
    fn the_scored_harness_gives_the_metrics_of_the_trace() {
        let tr = flown();
        let mut ticks = 0u64;
        let scored = crate::harness::fly_scored(&spec(), |_, _| ticks += 1);
        assert_eq!(ticks as usize, tr.truth.len());
        assert_eq!(scored, tr.metrics());
    }

    #[test]
    fn online_scoring_in_arrival_order_equals_scoring_the_whole_trace() {
        let tr = flown();
        let whole = tr.metrics();
        assert!(whole.hover_s > 5.0 && whole.landed, "{whole:?}");
        // as the monitor sees it: a tick's estimates and commands, then the plant's next truth;
        // heights every 5th tick; a restarted estimator's outputs up to 100 ticks late
        let mut o = Online::default();
        let mut late = Vec::new();
        let mut heights = tr.height.iter().peekable();
        for (i, t) in tr.truth.iter().enumerate() {
            let a = &tr.attitude[i];
            if (2000..2100).contains(&a.header.tick) {
                late.push(*a);
            } else {
                o.attitude(a);
            }
            if a.header.tick == 2200 {
                for a in late.drain(..) {
                    o.attitude(&a);
                }
            }
            while let Some(h) = heights.next_if(|h| h.header.tick <= t.header.tick) {
                o.height(h);
            }
            o.setpoint(&tr.setpoint[i]);
            o.motor(&tr.motor[i]);
            assert!(o.truth(t));
            assert!(!o.truth(t), "a repeated tick is not scored twice");
        }
        assert_eq!(o.ticks(), tr.truth.len() as u64);
        assert_eq!(o.finish(), whole);
    }
}
