//! Controllers: the commander (mission phases, the low-battery and lost-flow landings), the
//! hover outer loop (velocity damping, weak position hold with integral, second-order altitude
//! loop with a thrust trim) and the cascaded attitude loop (angle → rate → angular acceleration,
//! less a learnt torque trim → moment J·α + ω × Jω). Output: total thrust and three body
//! moments. Pure and deterministic; the mission state and every integrator are in the
//! published [`Setpoint`].
//!
//! The torque trim is a disturbance observer: the body's angular acceleration as measured
//! (the derivative of the rates, low-passed with `torque_trim_s`) less the angular
//! acceleration the motors were commanded (through the vehicle's identified motor lag, low-passed
//! the same) is the torque nobody commanded, a centre-of-mass offset's or a motor's spread; the
//! rate loop cancels it. In steady state it is the integral of the rate error it replaces, but a
//! commanded manoeuvre is in both terms and does not wind it up (a rate-error integral made the
//! write-up's 30° step overshoot 9-16 %).

use ipc_types::*;
use quad_config::{AttitudeGains, MissionStart, StackConfig};

mod commander;

/// A height estimate older than this is ignored (the altitude loop holds hover thrust), s.
pub const HEIGHT_STALE_S: f64 = 0.1;

/// Largest horizontal acceleration trim of the position integrator, m/s² (≈ 3° of tilt).
pub const POS_INTEGRAL_MAX: f64 = 0.5;

#[derive(Debug, Clone)]
pub struct Controller {
    cfg: StackConfig,
    /// The attitude loops' time constants for this vehicle (scaled by its motor lag).
    gains: AttitudeGains,
    /// Thrust-trim limits (lower, upper), m/s².
    trim: (f64, f64),
    /// Torque-trim limits per axis, rad/s².
    torque_trim: [f64; 3],
    sp: Setpoint,
    height: Option<HeightEst>,
    /// Tick on which the vehicle first entered HOVER (for scripted steps).
    hover_tick: Option<u64>,
}

/// The thrust trim's limits for a configuration, m/s² of vertical acceleration: ± the weight
/// error it may absorb (`hover.trim_authority` of g), the upper one bounded by half the
/// headroom of the vehicle's thrust at full PWM (the other half stays for control).
pub fn trim_limits(cfg: &StackConfig) -> (f64, f64) {
    let v = &cfg.vehicle;
    let headroom = 4.0 * v.thrust_of(v.omega_of_pwm(255.0)) / v.mass - v.gravity;
    let a = cfg.gains.hover.trim_authority * v.gravity;
    (-a, a.min(0.5 * headroom.max(0.0)))
}

/// The torque trim's limits per axis, rad/s²: `torque_trim_fraction` of the weight times the
/// lever (arm length for roll and pitch, yaw torque ratio for yaw), over the inertia.
pub fn torque_trim_limits(cfg: &StackConfig) -> [f64; 3] {
    let v = &cfg.vehicle;
    let w = v.mass * v.gravity * cfg.gains.attitude_control.torque_trim_fraction;
    let lever = [v.arm_length, v.arm_length, v.yaw_torque_ratio];
    std::array::from_fn(|i| w * lever[i] / v.inertia[i])
}

/// Everything the controller publishes for one tick.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Output {
    pub setpoint: Setpoint,
    pub attitude_cmd: AttitudeCmd,
    pub thrust_moments: ThrustMoments,
}

fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    (a + std::f64::consts::PI).rem_euclid(t) - std::f64::consts::PI
}

impl Controller {
    pub fn new(cfg: &StackConfig) -> Controller {
        let mut c = Controller {
            cfg: cfg.clone(),
            gains: cfg.attitude_gains(),
            trim: trim_limits(cfg),
            torque_trim: torque_trim_limits(cfg),
            sp: Setpoint::default(),
            height: None,
            hover_tick: None,
        };
        c.load_configured_mission();
        c.sp.target[2] = cfg.gains.mission.takeoff_height;
        c.sp.speed = cfg.gains.commander.speed;
        c
    }

    /// A fresh instance that continues from the last published setpoint and height estimate.
    pub fn resume(cfg: &StackConfig, last: &Setpoint, height: Option<&HeightEst>) -> Controller {
        let mut c = Controller::new(cfg);
        c.sp = *last;
        c.height = height.copied();
        if last.phase == phase::HOVER {
            c.hover_tick = Some(last.phase_tick);
        }
        c
    }

    fn secs(&self, now: u64, since: u64) -> f64 {
        now.saturating_sub(since) as f64 * TICK_S
    }

    /// Lands from where the vehicle is (an early landing: the setpoint starts at the
    /// current height setpoint, or at the estimate if that is lower).
    fn land_from(&mut self, tick: u64, h_est: f64) {
        self.sp.height = self.sp.height.min(h_est.max(0.0));
        self.enter(phase::LAND, tick);
    }

    /// The take-off's duration: `mission.takeoff_s` for `mission.takeoff_height`, the same
    /// climb rate to another height.
    fn takeoff_s(&self) -> f64 {
        let m = &self.cfg.gains.mission;
        m.takeoff_s * (self.sp.target[2] / m.takeoff_height)
    }

    fn enter(&mut self, p: u64, tick: u64) {
        self.sp.phase = p;
        self.sp.phase_tick = tick;
        if p == phase::HOVER {
            self.hover_tick = Some(tick);
        }
    }

    /// The attitude loops' time constants this controller flies.
    pub fn attitude_gains(&self) -> &AttitudeGains {
        &self.gains
    }

    /// Takes a battery sample into the filtered voltage (a sample that carries nothing or
    /// fails validation is ignored).
    fn battery(&mut self, b: &Battery) {
        if b.status != battery_status::VALID || b.validate().is_err() {
            return;
        }
        let v = &mut self.sp.battery_v;
        *v = if *v == 0.0 {
            b.voltage_v
        } else {
            *v + self.cfg.gains.battery.filter * (b.voltage_v - *v)
        };
    }

    /// One control tick. `height` and `battery` are given on ticks where they were due.
    pub fn step(
        &mut self,
        att: &AttitudeEst,
        height: Option<&HeightEst>,
        battery: Option<&Battery>,
    ) -> Output {
        if let Some(h) = height {
            self.height = Some(*h);
        }
        if let Some(b) = battery {
            self.battery(b);
        }
        let tick = att.header.tick;
        let m = self.cfg.gains.mission.clone();
        let hv = self.cfg.gains.hover.clone();
        let bg = self.cfg.gains.battery.clone();
        let g = self.cfg.vehicle.gravity;
        let h = self
            .height
            .filter(|h| self.secs(tick, h.header.tick) <= HEIGHT_STALE_S);
        let h_est = h.map(|h| h.height).unwrap_or(0.0);
        // the age of the newest accepted flow, from the newest height estimate however old (no
        // estimate yet: as old as the run)
        let flow_age = self
            .height
            .map_or(f64::INFINITY, |h| self.secs(tick, h.last_flow_tick));

        // ---- commander
        let airborne_phase = matches!(self.sp.phase, phase::TAKE_OFF | phase::HOVER);
        let low = self.sp.battery_v > 0.0 && self.sp.battery_v < bg.land_v;
        if !(low && airborne_phase) {
            self.sp.low_battery_tick = 0;
        } else if self.sp.low_battery_tick == 0 {
            self.sp.low_battery_tick = tick.max(1);
        }
        let low_for = if self.sp.low_battery_tick > 0 {
            self.secs(tick, self.sp.low_battery_tick)
        } else {
            0.0
        };
        let t_phase = self.secs(tick, self.sp.phase_tick);
        match self.sp.phase {
            phase::WAIT_CAL if att.valid == 1 => {
                self.sp.yaw = att.euler[2];
                self.sp.position = h.map(|h| h.position).unwrap_or([0.0; 2]);
                self.sp.target[0] = self.sp.position[0];
                self.sp.target[1] = self.sp.position[1];
                if m.start == MissionStart::Commanded {
                    self.sp.mode = mode::COMMANDED;
                    self.enter(phase::IDLE, tick);
                } else {
                    self.enter(phase::SPIN_UP, tick);
                }
            }
            phase::SPIN_UP if t_phase >= m.spin_up_s => self.enter(phase::TAKE_OFF, tick),
            phase::TAKE_OFF | phase::HOVER if low_for >= bg.land_after_s => {
                self.sp.land_reason = land_reason::LOW_BATTERY;
                self.land_from(tick, h_est);
            }
            phase::HOVER if flow_age >= hv.flow_land_s => {
                self.sp.land_reason = land_reason::FLOW_LOST;
                self.land_from(tick, h_est);
            }
            phase::TAKE_OFF if t_phase >= self.takeoff_s() => self.enter(phase::HOVER, tick),
            phase::HOVER if self.sp.mode == mode::MISSION && self.sp.mission_len == 0 && t_phase >= m.hover_s => {
                self.enter(phase::LAND, tick)
            }
            phase::HOVER if self.sp.mode == mode::MISSION && self.mission_flown() => {
                self.enter(phase::LAND, tick)
            }
            phase::LAND if self.sp.height <= 0.0 && h_est < 0.03 => self.enter(phase::LANDED, tick),
            _ => {}
        }
        let t_phase = self.secs(tick, self.sp.phase_tick);
        let p = self.sp.phase;
        // the setpoint's own velocity and acceleration (a go-to, a velocity command, a
        // mission): the feed-forward
        let (mut ff, mut ffa) = ([0.0; 3], [0.0; 3]);
        let (h_des, hdot_des) = match p {
            phase::TAKE_OFF => {
                let (top, t_up) = (self.sp.target[2], self.takeoff_s());
                let r = (t_phase / t_up).min(1.0);
                (top * r, if r < 1.0 { top / t_up } else { 0.0 })
            }
            phase::HOVER => {
                let est = h.map(|h| [h.position[0], h.position[1], h.height]);
                (ff, ffa) = self.guide(tick, est);
                (self.sp.height, ff[2])
            }
            phase::LAND => {
                // down from wherever the landing began (the setpoint of the tick before)
                let hd = self.sp.height - m.land_speed * TICK_S;
                (hd.max(-0.2), if hd > -0.2 { -m.land_speed } else { 0.0 })
            }
            _ => (0.0, 0.0),
        };
        self.sp.height = h_des;
        self.sp.armed = matches!(
            p,
            phase::SPIN_UP | phase::TAKE_OFF | phase::HOVER | phase::LAND | phase::ARMED
        ) as u64;
        let flying = matches!(p, phase::TAKE_OFF | phase::HOVER | phase::LAND);

        // scripted attitude steps (experiments)
        self.sp.override_att = 0;
        if let (phase::HOVER, Some(t0)) = (p, self.hover_tick) {
            let t = self.secs(tick, t0);
            for s in &m.attitude_steps {
                if t >= s[0] && t < s[0] + m.step_hold_s {
                    self.sp.override_att = 1;
                    self.sp.attitude = [s[1].to_radians(), s[2].to_radians()];
                }
            }
        }

        // ---- hover outer loop
        let (roll, pitch, yaw) = (att.euler[0], att.euler[1], att.euler[2]);
        let mut acc = [0.0; 3];
        if flying {
            if let Some(he) = h {
                let e = h_des - he.height;
                let wn = hv.height_omega_n;
                let pd = wn * wn * e + 2.0 * hv.height_zeta * wn * (hdot_des - he.vz);
                // thrust trim: integrates on every fresh estimate (also on the floor, where a
                // vehicle heavier than configured would otherwise never lift off), except
                // while the command sits at its limit with the error pushing it further
                let unclamped = pd + self.sp.alt_integral;
                let pushing = (unclamped >= hv.max_accel_z && e > 0.0)
                    || (unclamped <= -hv.max_accel_z && e < 0.0);
                if hv.height_ki > 0.0 && !pushing {
                    let (lo, hi) = self.trim;
                    self.sp.alt_integral =
                        (self.sp.alt_integral + hv.height_ki * e * TICK_S).clamp(lo, hi);
                }
                acc[2] = pd + self.sp.alt_integral + ffa[2];
                // without flow (older than flow_hold_s in the hover or the landing): hold the
                // trimmed attitude, no velocity damping on a velocity nobody measures
                let flow_held =
                    matches!(p, phase::HOVER | phase::LAND) && flow_age > hv.flow_hold_s;
                if he.height > 0.08 && flow_held {
                    acc[0] = -self.sp.pos_integral[0];
                    acc[1] = -self.sp.pos_integral[1];
                } else if he.height > 0.08 {
                    let (s, c) = yaw.sin_cos();
                    // the setpoint's velocity in the body-yaw frame. (Not its acceleration: a
                    // sustained tilt shows in the accelerometer as level, so the complementary
                    // filter's estimate lags the true tilt and a horizontal acceleration
                    // feed-forward over-accelerates: `experiment mission` flew config/square.toml
                    // about twice as far from the setpoint with it.)
                    let vd = [c * ff[0] + s * ff[1], -s * ff[0] + c * ff[1]];
                    let mut a = [
                        -(he.v_body[0] - vd[0]) / hv.tau_velocity,
                        -(he.v_body[1] - vd[1]) / hv.tau_velocity,
                    ];
                    if hv.position_hold {
                        let ew = [
                            he.position[0] - self.sp.position[0],
                            he.position[1] - self.sp.position[1],
                        ];
                        let eb = [c * ew[0] + s * ew[1], -s * ew[0] + c * ew[1]];
                        let kp = 1.0 / (hv.tau_velocity * hv.tau_position);
                        // integral with T_i = τp, in the body-yaw frame (where a tilt offset
                        // from a gyro bias or a CoG offset lives); integrates on ticks with a
                        // fresh estimate only, so that a held estimate cannot wind it up
                        let ki = kp / hv.tau_position;
                        // (and not while the setpoint moves: the lag behind it is no offset)
                        let fresh_tick = height.is_some() && ff == [0.0; 3];
                        for i in 0..2 {
                            if fresh_tick && p == phase::HOVER {
                                let dt = HEIGHT.divider as f64 * TICK_S;
                                self.sp.pos_integral[i] = (self.sp.pos_integral[i]
                                    + ki * eb[i] * dt)
                                    .clamp(-POS_INTEGRAL_MAX, POS_INTEGRAL_MAX);
                            }
                            a[i] -= kp * eb[i] + self.sp.pos_integral[i];
                        }
                    }
                    acc[0] = a[0];
                    acc[1] = a[1];
                }
            } else {
                acc[2] = self.sp.alt_integral;
            }
            acc[2] = acc[2].clamp(-hv.max_accel_z, hv.max_accel_z);
        }
        let max_tilt = self.cfg.gains.attitude_control.max_tilt_deg.to_radians();
        let mut euler_des = [
            (-acc[1] / g).clamp(-max_tilt, max_tilt),
            (acc[0] / g).clamp(-max_tilt, max_tilt),
            self.sp.yaw,
        ];
        if self.sp.override_att == 1 {
            euler_des[0] = self.sp.attitude[0];
            euler_des[1] = self.sp.attitude[1];
        }
        let tilt_cos = (roll.cos() * pitch.cos()).max(0.7);
        let thrust = if flying {
            self.cfg.vehicle.mass * (g + acc[2]) / tilt_cos
        } else {
            0.0
        };

        // ---- cascaded attitude loop, less the torque trim while flying (from the take-off on:
        // a torque offset is there the moment the vehicle lifts off)
        let ag = self.gains;
        let w = att.rates;
        let mut rates_des = [0.0; 3];
        let mut alpha = [0.0; 3];
        // the commanded angular acceleration reaches the body through the motors' lag
        let lag = 1.0 - (-TICK_S / ag.motor_tau).exp();
        let sp = &mut self.sp;
        for i in 0..3 {
            let err = if i == 2 {
                wrap(euler_des[i] - att.euler[i])
            } else {
                euler_des[i] - att.euler[i]
            };
            rates_des[i] = err / ag.tau_angle[i];
            let t = ag.torque_trim_s[i];
            if flying && t > 0.0 {
                // measured minus commanded angular acceleration, both low-passed with t:
                // LP(ω') = (ω − LP(ω))/t
                let a = TICK_S / t;
                sp.trim_rates[i] += a * (w[i] - sp.trim_rates[i]);
                sp.trim_applied_lp[i] += a * (sp.trim_applied[i] - sp.trim_applied_lp[i]);
                let lim = self.torque_trim[i];
                sp.torque_trim[i] =
                    ((w[i] - sp.trim_rates[i]) / t - sp.trim_applied_lp[i]).clamp(-lim, lim);
            } else {
                (sp.trim_rates[i], sp.trim_applied[i], sp.trim_applied_lp[i]) = (w[i], 0.0, 0.0);
                sp.torque_trim[i] = 0.0;
            }
            alpha[i] = (rates_des[i] - w[i]) / ag.tau_rate[i] - sp.torque_trim[i];
            sp.trim_applied[i] += lag * (alpha[i] - sp.trim_applied[i]);
        }
        let j = self.cfg.vehicle.inertia;
        let jw = [j[0] * w[0], j[1] * w[1], j[2] * w[2]];
        let cross = [
            w[1] * jw[2] - w[2] * jw[1],
            w[2] * jw[0] - w[0] * jw[2],
            w[0] * jw[1] - w[1] * jw[0],
        ];
        let moments = if flying {
            std::array::from_fn(|i| j[i] * alpha[i] + cross[i])
        } else {
            [0.0; 3]
        };

        let hdr = att.header;
        self.sp.header = hdr;
        Output {
            setpoint: self.sp,
            attitude_cmd: AttitudeCmd {
                header: hdr,
                euler: euler_des,
                rates: rates_des,
                accel: acc,
                thrust,
            },
            thrust_moments: ThrustMoments {
                header: hdr,
                thrust,
                moments,
                armed: self.sp.armed,
                phase: p,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn att(tick: u64, euler: [f64; 3], rates: [f64; 3]) -> AttitudeEst {
        AttitudeEst {
            header: Header::at(tick),
            euler,
            rates,
            valid: 1,
            ..Default::default()
        }
    }

    fn hover_ctrl() -> (Controller, StackConfig) {
        let cfg = StackConfig::defaults();
        let mut c = Controller::new(&cfg);
        let h = HeightEst {
            header: Header::at(0),
            height: 0.5,
            height_valid: 1,
            ..Default::default()
        };
        c.step(&att(0, [0.0; 3], [0.0; 3]), Some(&h), None);
        (c, cfg)
    }

    #[test]
    fn mission_phases_follow_the_timeline() {
        let cfg = StackConfig::defaults();
        let mut c = Controller::new(&cfg);
        let mut not_valid = att(0, [0.0; 3], [0.0; 3]);
        not_valid.valid = 0;
        let o = c.step(&not_valid, None, None);
        assert_eq!(o.setpoint.phase, phase::WAIT_CAL);
        assert_eq!(
            o.thrust_moments.armed, 0,
            "no arming before the bias is valid"
        );
        let mut phases = vec![];
        for k in 1..(40 * 500) {
            let h = HeightEst {
                header: Header::at(k),
                height: 0.5,
                height_valid: 1,
                ..Default::default()
            };
            let o = c.step(
                &att(k, [0.0; 3], [0.0; 3]),
                HEIGHT.due(k).then_some(&h),
                None,
            );
            if phases.last() != Some(&o.setpoint.phase) {
                phases.push(o.setpoint.phase);
            }
        }
        assert_eq!(
            phases,
            vec![phase::SPIN_UP, phase::TAKE_OFF, phase::HOVER, phase::LAND]
        );
    }

    #[test]
    fn altitude_law_and_tilt_compensation() {
        let (mut c, cfg) = hover_ctrl();
        // jump to hover: h_des 0.5 (the setpoint at its target), estimate 0.4 rising at 0.1 m/s,
        // level
        c.sp.phase = phase::HOVER;
        c.sp.phase_tick = 1;
        c.sp.height = 0.5;
        let h = HeightEst {
            header: Header::at(5),
            height: 0.4,
            vz: 0.1,
            height_valid: 1,
            ..Default::default()
        };
        c.cfg.gains.hover.height_ki = 0.0;
        let o = c.step(&att(5, [0.0; 3], [0.0; 3]), Some(&h), None);
        let hv = &cfg.gains.hover;
        let az = hv.height_omega_n.powi(2) * 0.1 - 2.0 * hv.height_zeta * hv.height_omega_n * 0.1;
        let f = cfg.vehicle.mass * (cfg.vehicle.gravity + az);
        assert!((o.thrust_moments.thrust - f).abs() < 1e-12);
        // tilted 20°: thrust divided by cos φ cos θ
        let o = c.step(&att(6, [0.2, 0.1, 0.0], [0.0; 3]), None, None);
        assert!((o.thrust_moments.thrust - f / (0.2f64.cos() * 0.1f64.cos())).abs() < 1e-9);
    }

    #[test]
    fn velocity_damping_commands_opposite_tilt() {
        let (mut c, _) = hover_ctrl();
        c.sp.phase = phase::HOVER;
        c.cfg.gains.hover.position_hold = false;
        // drifting +x and +y: pitch back (negative) and roll towards +x rotation (positive φ → −y)
        let h = HeightEst {
            header: Header::at(5),
            height: 0.5,
            v_body: [0.3, 0.2],
            height_valid: 1,
            ..Default::default()
        };
        let o = c.step(&att(5, [0.0; 3], [0.0; 3]), Some(&h), None);
        let g = 9.81;
        assert!((o.attitude_cmd.euler[1] - (-0.3 / g)).abs() < 1e-12);
        assert!((o.attitude_cmd.euler[0] - (0.2 / g)).abs() < 1e-12);
    }

    #[test]
    fn position_integral_trims_a_steady_offset_and_resumes() {
        let (mut c, cfg) = hover_ctrl();
        c.sp.phase = phase::HOVER;
        c.sp.phase_tick = 0;
        c.sp.position = [0.0; 2];
        c.sp.height = 0.5; // at its target: the setpoint stands still
        let hv = cfg.gains.hover.clone();
        // estimated 0.2 m ahead (+x) at yaw 0: the integrator grows at e/(τv τp²) per second
        let h = |k| HeightEst {
            header: Header::at(k),
            height: 0.5,
            position: [0.2, 0.0],
            height_valid: 1,
            last_flow_tick: k,
            ..Default::default()
        };
        let mut last = Setpoint::default();
        for k in (5..5 + 500).step_by(5) {
            last = c
                .step(&att(k, [0.0; 3], [0.0; 3]), Some(&h(k)), None)
                .setpoint;
        }
        let ki = 1.0 / (hv.tau_velocity * hv.tau_position * hv.tau_position);
        let expect = ki * 0.2 * 100.0 * 5.0 * TICK_S;
        assert!(
            (last.pos_integral[0] - expect).abs() < 1e-12,
            "{:?}",
            last.pos_integral
        );
        assert_eq!(last.pos_integral[1], 0.0);
        // it adds to the proportional command: pitch back harder than P alone
        let o = c.step(&att(505, [0.0; 3], [0.0; 3]), Some(&h(505)), None);
        let p_only = -0.2 / (hv.tau_velocity * hv.tau_position) / 9.81;
        assert!(o.attitude_cmd.euler[1] < p_only - 1e-4);
        // a fresh instance resumed from the setpoint continues bit-identically
        let mut r = Controller::resume(&cfg, &o.setpoint, Some(&h(505)));
        for k in (510..600).step_by(5) {
            let a = c.step(&att(k, [0.0; 3], [0.0; 3]), Some(&h(k)), None);
            let b = r.step(&att(k, [0.0; 3], [0.0; 3]), Some(&h(k)), None);
            assert_eq!(a, b);
        }
    }

    #[test]
    fn cascade_gives_j_alpha_plus_gyroscopic() {
        let (mut c, cfg) = hover_ctrl();
        c.sp.phase = phase::HOVER;
        let h = HeightEst {
            header: Header::at(5),
            height: 0.5,
            height_valid: 1,
            ..Default::default()
        };
        let w = [0.1, -0.2, 0.05];
        let o = c.step(&att(5, [0.05, 0.0, 0.0], w), Some(&h), None);
        let ac = cfg.attitude_gains();
        let j = cfg.vehicle.inertia;
        let rd = (o.attitude_cmd.euler[0] - 0.05) / ac.tau_angle[0];
        // the torque trim is in too (its first step sees the rate's change since hover_ctrl)
        let trim = o.setpoint.torque_trim[0];
        let alpha = (rd - w[0]) / ac.tau_rate[0] - trim;
        let cross = w[1] * j[2] * w[2] - w[2] * j[1] * w[1];
        assert!((o.thrust_moments.moments[0] - (j[0] * alpha + cross)).abs() < 1e-15);
    }

    #[test]
    fn stale_height_is_ignored() {
        let (mut c, _) = hover_ctrl();
        c.sp.phase = phase::HOVER;
        c.sp.alt_integral = 0.0;
        c.cfg.gains.hover.height_ki = 0.0;
        let h = HeightEst {
            header: Header::at(5),
            height: 0.2,
            height_valid: 1,
            ..Default::default()
        };
        c.step(&att(5, [0.0; 3], [0.0; 3]), Some(&h), None);
        // 200 ms later with no new estimate: no altitude correction, no tilt
        let o = c.step(&att(105, [0.0; 3], [0.0; 3]), None, None);
        assert_eq!(o.attitude_cmd.accel, [0.0; 3]);
    }

    /// A vertical point mass flown by the controller whose thrust is `thrust_gain` times what
    /// it commands (a config κ too high by 20 % gives 1/1.2); returns the height after `secs`
    /// of hover and the setpoint.
    fn vertical_loop(
        cfg: &StackConfig,
        thrust_gain: f64,
        mass_gain: f64,
        secs: f64,
    ) -> (f64, Setpoint) {
        let mut c = Controller::new(cfg);
        let m = cfg.vehicle.mass * mass_gain;
        let (mut z, mut vz) = (0.0f64, 0.0f64);
        let mut last = Setpoint::default();
        let n = ((secs + 3.0) / TICK_S) as u64;
        for k in 0..n {
            let he = HeightEst {
                header: Header::at(k),
                height: z,
                vz,
                height_valid: (z > 0.04) as u64,
                last_flow_tick: k,
                ..Default::default()
            };
            let o = c.step(
                &att(k, [0.0; 3], [0.0; 3]),
                HEIGHT.due(k).then_some(&he),
                None,
            );
            let thrust = o.thrust_moments.thrust * thrust_gain;
            let a = thrust / m - 9.81;
            vz += a * TICK_S;
            z += vz * TICK_S;
            if z < 0.0 {
                (z, vz) = (0.0, vz.max(0.0));
            }
            last = o.setpoint;
        }
        (z, last)
    }

    fn long_hover() -> StackConfig {
        StackConfig::defaults()
            .with_overrides(&["mission.hover_s=100".into()])
            .unwrap()
    }

    #[test]
    fn the_thrust_trim_absorbs_twenty_percent_of_kappa_or_mass_error() {
        let cfg = long_hover();
        for (label, tg, mg) in [
            ("kappa 20 % too high", 1.0 / 1.2, 1.0),
            ("kappa 20 % too low", 1.0 / 0.8, 1.0),
            ("mass 20 % too low", 1.0, 1.0 / 0.8),
            ("mass 20 % too high", 1.0, 1.0 / 1.2),
        ] {
            let (z, sp) = vertical_loop(&cfg, tg, mg, 20.0);
            assert!((z - 0.5).abs() < 0.01, "{label}: height {z}");
            assert_eq!(sp.phase, phase::HOVER);
            // the trim is what the error needs: g·(1/(gain) − 1)
            let need = 9.81 * (mg / tg - 1.0);
            assert!(
                (sp.alt_integral - need).abs() < 0.05,
                "{label}: trim {} vs {need}",
                sp.alt_integral
            );
        }
        // beyond the authority the trim stays within its limit, and stops growing where the
        // command is at its own (no windup past either)
        let (lo, hi) = trim_limits(&cfg);
        let (z, sp) = vertical_loop(&cfg, 0.5, 1.0, 20.0);
        assert!(
            z == 0.0 && sp.alt_integral <= hi && sp.alt_integral > 0.5 * hi,
            "{z} {}",
            sp.alt_integral
        );
        assert!(lo < 0.0 && hi <= cfg.gains.hover.trim_authority * 9.81);
    }

    #[test]
    fn trim_limits_follow_the_configured_vehicle() {
        let cfg = StackConfig::defaults();
        let (lo, hi) = trim_limits(&cfg);
        assert!((lo + cfg.gains.hover.trim_authority * cfg.vehicle.gravity).abs() < 1e-12);
        assert_eq!(hi, -lo, "the course vehicle has headroom to spare");
        // a vehicle with little headroom: the upper limit is half of it
        let weak = cfg
            .with_overrides(&["vehicle.kappa=2.0e-8".into()])
            .unwrap();
        let (_, hi) = trim_limits(&weak);
        let v = &weak.vehicle;
        let om = (255.0 - v.pwm_offset) / v.pwm_slope;
        let headroom = 4.0 * 2.0e-8 * om * om * v.factor_at(om) / v.mass - v.gravity;
        assert!(0.5 * headroom < weak.gains.hover.trim_authority * v.gravity);
        assert!((hi - 0.5 * headroom).abs() < 1e-9, "{hi} vs {headroom}");
    }

    #[test]
    fn the_torque_trim_cancels_a_steady_torque() {
        // roll axis alone: J·ω' = M + d with a centre-of-mass torque d, the moment reaching the
        // body through the motors' lag
        let cfg = long_hover();
        let j = cfg.vehicle.inertia[0];
        let d = 0.002 * cfg.vehicle.mass * cfg.vehicle.gravity; // a 2 mm offset
        let run = |cfg: &StackConfig| {
            let mut c = Controller::new(cfg);
            c.sp.phase = phase::HOVER;
            c.sp.phase_tick = 0;
            let (mut th, mut w, mut applied) = (0.0f64, 0.0f64, 0.0f64);
            let lag = 1.0 - (-TICK_S / cfg.vehicle.motor_tau_up).exp();
            for k in 0..(10.0 / TICK_S) as u64 {
                let he = HeightEst {
                    header: Header::at(k),
                    height: 0.5,
                    height_valid: 1,
                    last_flow_tick: k,
                    ..Default::default()
                };
                let o = c.step(
                    &att(k, [th, 0.0, 0.0], [w, 0.0, 0.0]),
                    HEIGHT.due(k).then_some(&he),
                    None,
                );
                applied += lag * (o.thrust_moments.moments[0] - applied);
                w += (applied + d) / j * TICK_S;
                th += w * TICK_S;
            }
            (th, c.sp.torque_trim[0])
        };
        let (th, i) = run(&cfg);
        assert!(th.abs() < 1e-4, "angle error with the trim: {th}");
        assert!(
            (i * j - d).abs() < 1e-7,
            "the trim is the torque: {}",
            i * j
        );
        // without it the P cascade leaves e = d·τa·τr/J
        let p_only = cfg
            .with_overrides(&["attitude_control.torque_trim_s=[0.0, 0.0, 0.0]".into()])
            .unwrap();
        let (th, _) = run(&p_only);
        let ac = &cfg.gains.attitude_control;
        let want = d * ac.tau_angle[0] * ac.tau_rate[0] / j;
        assert!((th / want - 1.0).abs() < 0.02, "{th} vs {want}");
    }

    fn hover_at(c: &mut Controller, k: u64, flow_tick: u64, battery: Option<f64>) -> Output {
        let he = HeightEst {
            header: Header::at(k),
            height: 0.5,
            height_valid: 1,
            last_flow_tick: flow_tick,
            v_body: [0.3, 0.0],
            ..Default::default()
        };
        let b = battery.map(|v| Battery {
            header: Header::at(k),
            voltage_v: v,
            status: battery_status::VALID,
        });
        c.step(
            &att(k, [0.0; 3], [0.0; 3]),
            HEIGHT.due(k).then_some(&he),
            b.as_ref().filter(|_| BATTERY.due(k)),
        )
    }

    #[test]
    fn a_low_battery_lands_after_its_delay_and_says_why() {
        let cfg = long_hover();
        let mut c = Controller::new(&cfg);
        c.sp.phase = phase::HOVER;
        let bg = cfg.gains.battery.clone();
        let mut k = 5;
        // a healthy battery: nothing happens
        while k < 1000 {
            let o = hover_at(&mut c, k, k, Some(3.9));
            assert_eq!(o.setpoint.phase, phase::HOVER);
            k += 1;
        }
        // the voltage drops below the threshold: the filter follows, then the delay runs
        let mut landed_at = None;
        while k < 4000 {
            let o = hover_at(&mut c, k, k, Some(3.0));
            if o.setpoint.phase == phase::LAND {
                assert_eq!(o.setpoint.land_reason, land_reason::LOW_BATTERY);
                landed_at = Some(k);
                break;
            }
            k += 1;
        }
        let below = o_low_tick(&mut Controller::new(&cfg), bg.filter);
        let at = landed_at.expect("lands");
        let t = (at - 1000) as f64 * TICK_S;
        assert!(
            t >= bg.land_after_s && t < bg.land_after_s + below + 0.05,
            "{t} s"
        );
        // a dip shorter than the delay does not land
        let mut c = Controller::new(&cfg);
        c.sp.phase = phase::HOVER;
        for k in 5..3000u64 {
            let v = if (1000..1100).contains(&k) { 2.5 } else { 3.9 };
            assert_eq!(
                hover_at(&mut c, k, k, Some(v)).setpoint.phase,
                phase::HOVER,
                "{k}"
            );
        }
    }

    /// Seconds the filtered voltage takes from 3.9 V to below the threshold on 3.0 V samples.
    fn o_low_tick(c: &mut Controller, filter: f64) -> f64 {
        let land = c.cfg.gains.battery.land_v;
        let (mut v, mut n) = (3.9f64, 0);
        while v >= land {
            v += filter * (3.0 - v);
            n += 1;
        }
        n as f64 * BATTERY.divider as f64 * TICK_S
    }

    #[test]
    fn lost_flow_holds_the_trimmed_level_then_lands() {
        let cfg = long_hover();
        let hv = cfg.gains.hover.clone();
        let mut c = Controller::new(&cfg);
        c.sp.phase = phase::HOVER;
        c.sp.pos_integral = [0.1, -0.05];
        // fresh flow reporting 0.3 m/s forward: the damping pitches back
        let o = hover_at(&mut c, 5, 5, None);
        assert!(
            o.attitude_cmd.euler[1] < -0.02,
            "{:?}",
            o.attitude_cmd.euler
        );
        // flow last seen at tick 5: after flow_hold_s the command is the trim alone
        let k = 5 + (hv.flow_hold_s / TICK_S) as u64 + 10;
        let o = hover_at(&mut c, k, 5, None);
        let g = cfg.vehicle.gravity;
        assert!((o.attitude_cmd.euler[1] - (-c.sp.pos_integral[0] / g)).abs() < 1e-12);
        assert!((o.attitude_cmd.euler[0] - (c.sp.pos_integral[1] / g)).abs() < 1e-12);
        assert_eq!(o.setpoint.phase, phase::HOVER);
        // lost for flow_land_s: land, and say why
        let mut k = k;
        let landed = loop {
            k += 1;
            let o = hover_at(&mut c, k, 5, None);
            if o.setpoint.phase == phase::LAND {
                break k;
            }
        };
        assert_eq!(c.sp.land_reason, land_reason::FLOW_LOST);
        assert!(((landed - 5) as f64 * TICK_S - hv.flow_land_s).abs() < 0.011);
    }

    #[test]
    fn slower_motors_scale_the_attitude_time_constants() {
        let cfg = StackConfig::defaults();
        let v = &cfg.vehicle;
        let tuned = cfg.gains.attitude_control.tuned_motor_tau;
        let own = (v.motor_tau_up.max(v.motor_tau_down) / tuned).max(1.0);
        assert_eq!(cfg.attitude_gains().scale, own);
        assert!(
            own < 1.05,
            "the course vehicle is the one the gains were tuned for"
        );
        let slow = cfg
            .with_overrides(&[
                "vehicle.motor_tau_up=0.05".into(),
                "vehicle.motor_tau_down=0.06".into(),
            ])
            .unwrap();
        let g = slow.attitude_gains();
        assert!((g.scale - 2.0).abs() < 1e-12);
        let ac = &cfg.gains.attitude_control;
        assert!((g.tau_rate[0] - 2.0 * ac.tau_rate[0]).abs() < 1e-15);
        assert!((g.tau_angle[2] - 2.0 * ac.tau_angle[2]).abs() < 1e-15);
        // faster motors keep the configured ones
        let fast = cfg
            .with_overrides(&[
                "vehicle.motor_tau_up=0.02".into(),
                "vehicle.motor_tau_down=0.02".into(),
            ])
            .unwrap();
        assert_eq!(fast.attitude_gains().tau_rate, ac.tau_rate);
    }

    #[test]
    fn a_commanded_manoeuvre_does_not_wind_the_torque_trim_up() {
        // the roll axis of a vehicle as configured (the moment through the motor lag), no
        // disturbance: a 30° roll step leaves the trim near zero
        let cfg = long_hover();
        let j = cfg.vehicle.inertia[0];
        let mut c = Controller::new(&cfg);
        c.sp.phase = phase::HOVER;
        c.sp.override_att = 0;
        let lag = 1.0 - (-TICK_S / cfg.vehicle.motor_tau_up).exp();
        let (mut th, mut w, mut applied) = (0.0f64, 0.0f64, 0.0f64);
        let mut worst = 0.0f64;
        for k in 0..(3.0 / TICK_S) as u64 {
            let he = HeightEst {
                header: Header::at(k),
                height: 0.5,
                height_valid: 1,
                last_flow_tick: k,
                ..Default::default()
            };
            if k == 500 {
                c.cfg.gains.mission.attitude_steps = vec![];
            }
            let mut a = att(k, [th, 0.0, 0.0], [w, 0.0, 0.0]);
            a.euler[0] = th - if k >= 500 { 30f64.to_radians() } else { 0.0 };
            let o = c.step(&a, HEIGHT.due(k).then_some(&he), None);
            applied += lag * (o.thrust_moments.moments[0] - applied);
            w += applied / j * TICK_S;
            th += w * TICK_S;
            worst = worst.max(o.setpoint.torque_trim[0].abs());
        }
        // a 30° step needs angular accelerations of hundreds of rad/s²; the trim stays a few
        let peak_alpha = 30f64.to_radians()
            / (cfg.gains.attitude_control.tau_angle[0] * cfg.gains.attitude_control.tau_rate[0]);
        assert!(worst < 0.02 * peak_alpha, "trim {worst} vs α {peak_alpha}");
    }
}
