//! A run's samples, per topic, and the figures computed from them (RMS errors against truth,
//! hover duration, events). Filled by the harness directly, or by the monitor from the topics.

use crate::harness::TickOut;
use ipc_types::*;
use plant::Frame;
use serde::Serialize;

#[derive(Debug, Default, Clone)]
pub struct Trace {
    pub truth: Vec<Truth>,
    pub attitude: Vec<AttitudeEst>,
    pub height: Vec<HeightEst>,
    pub setpoint: Vec<Setpoint>,
    pub attitude_cmd: Vec<AttitudeCmd>,
    pub motor: Vec<MotorPwm>,
}

#[derive(Debug, Default, Clone, Serialize, PartialEq)]
pub struct Metrics {
    pub ticks: u64,
    pub sim_time_s: f64,
    /// Time in the HOVER phase (airborne), s.
    pub hover_s: f64,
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
    /// RMS errors during HOVER.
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

    /// The ground-truth trajectory as raw bytes (the message layout, with the transport fields
    /// `instance_id` and `seq` zeroed), for bit-exact comparison of runs.
    pub fn truth_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.truth.len() * std::mem::size_of::<Truth>());
        for t in &self.truth {
            let mut t = *t;
            t.header.instance_id = 0;
            t.header.seq = 0;
            out.extend_from_slice(as_bytes(&t));
        }
        out
    }

    pub fn metrics(&self) -> Metrics {
        let mut m = Metrics {
            ticks: self.truth.len() as u64,
            ..Default::default()
        };
        m.sim_time_s = self
            .truth
            .last()
            .map(|t| t.header.sim_time_ns as f64 * 1e-9)
            .unwrap_or(0.0);
        let start = self.truth.first().map(|t| t.position).unwrap_or_default();
        let mut sq = [0.0f64; 8];
        let mut n = 0usize;
        let mut height = self.height.iter().peekable();
        let mut last_h: Option<&HeightEst> = None;
        // estimates and setpoints joined by tick (robust to a restarted stage's gap)
        let att: std::collections::HashMap<u64, &AttitudeEst> =
            self.attitude.iter().map(|a| (a.header.tick, a)).collect();
        let sps: std::collections::HashMap<u64, &Setpoint> =
            self.setpoint.iter().map(|a| (a.header.tick, a)).collect();
        let mut takeoff: Option<u64> = None;
        let mut end_tick = 0;
        for t in self.truth.iter() {
            while let Some(h) = height.peek() {
                if h.header.tick <= t.header.tick {
                    last_h = height.next();
                } else {
                    break;
                }
            }
            end_tick = t.header.tick;
            if t.events & truth_events::COLLISION != 0 {
                m.collision = true;
                m.impact_speed = t.impact_speed;
            }
            if t.events & truth_events::CRASH != 0 {
                m.crash = true;
                m.impact_speed = t.impact_speed;
            }
            if t.on_ground == 0 && takeoff.is_none() {
                takeoff = Some(t.header.tick);
            }
            let dxy =
                ((t.position[0] - start[0]).powi(2) + (t.position[1] - start[1]).powi(2)).sqrt();
            m.max_horizontal_m = m.max_horizontal_m.max(dxy);
            if t.on_ground == 0 {
                let tilt = (t.euler[0].cos() * t.euler[1].cos())
                    .clamp(-1.0, 1.0)
                    .acos()
                    .to_degrees();
                m.max_tilt_deg = m.max_tilt_deg.max(tilt);
            }
            let (Some(a), Some(sp)) = (att.get(&t.header.tick), sps.get(&t.header.tick)) else {
                continue;
            };
            if sp.phase == phase::LANDED {
                m.landed = true;
            }
            if sp.phase != phase::HOVER || t.on_ground == 1 {
                continue;
            }
            m.final_horizontal_m = dxy;
            n += 1;
            let wrap = |x: f64| {
                (x + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
            };
            sq[0] += (a.euler[0] - t.euler[0]).powi(2);
            sq[1] += (a.euler[1] - t.euler[1]).powi(2);
            sq[2] += wrap(a.euler[2] - t.euler[2]).powi(2);
            sq[7] += (t.position[2] - sp.height).powi(2);
            if let Some(h) = last_h {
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
        let hover_ticks = n as f64;
        m.hover_s = hover_ticks * TICK_S;
        m.airborne_s = takeoff
            .map(|t0| (end_tick - t0) as f64 * TICK_S)
            .unwrap_or(0.0);
        let rms = |s: f64| if n > 0 { (s / hover_ticks).sqrt() } else { 0.0 };
        m.rms_roll_deg = rms(sq[0]).to_degrees();
        m.rms_pitch_deg = rms(sq[1]).to_degrees();
        m.rms_yaw_deg = rms(sq[2]).to_degrees();
        m.rms_height_m = rms(sq[3]);
        m.rms_vz_m_s = rms(sq[4]);
        m.rms_vxy_m_s = rms(sq[5]);
        m.rms_position_m = rms(sq[6]);
        m.rms_height_tracking_m = rms(sq[7]);
        if let Some(h) = self.height.last() {
            m.range_rejected = h.range_rejected;
            m.flow_rejected = h.flow_rejected;
        }
        m.pwm_clamped = self.motor.last().map(|p| p.clamped).unwrap_or(0);
        m
    }
}

pub use ipc_types::as_bytes;
