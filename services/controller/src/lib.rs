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
    /// Shared, so that a step borrows its sections without copying them (the mission's
    /// waypoints are a vector).
    cfg: std::sync::Arc<StackConfig>,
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
            cfg: std::sync::Arc::new(cfg.clone()),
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
        let cfg = std::sync::Arc::clone(&self.cfg);
        let (m, hv, bg) = (&cfg.gains.mission, &cfg.gains.hover, &cfg.gains.battery);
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
            phase::HOVER
                if self.sp.mode == mode::MISSION
                    && self.sp.mission_len == 0
                    && t_phase >= m.hover_s =>
            {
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
mod tests;
