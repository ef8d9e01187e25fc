//! Controllers: the commander (mission phases), the hover outer loop (velocity damping, weak
//! position hold, second-order altitude loop) and the cascaded attitude loop (angle → rate →
//! angular acceleration → moment J·α + ω × Jω). Output: total thrust and three body moments.
//! Pure and deterministic; the mission state is in the published [`Setpoint`].

use ipc_types::*;
use quad_config::StackConfig;

/// A height estimate older than this is ignored (the altitude loop holds hover thrust), s.
pub const HEIGHT_STALE_S: f64 = 0.1;

/// Largest horizontal acceleration trim of the position integrator, m/s² (≈ 3° of tilt).
pub const POS_INTEGRAL_MAX: f64 = 0.5;

#[derive(Debug, Clone)]
pub struct Controller {
    cfg: StackConfig,
    sp: Setpoint,
    height: Option<HeightEst>,
    /// Tick on which the vehicle first entered HOVER (for scripted steps).
    hover_tick: Option<u64>,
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
        Controller {
            cfg: cfg.clone(),
            sp: Setpoint::default(),
            height: None,
            hover_tick: None,
        }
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

    fn enter(&mut self, p: u64, tick: u64) {
        self.sp.phase = p;
        self.sp.phase_tick = tick;
        if p == phase::HOVER {
            self.hover_tick = Some(tick);
        }
    }

    /// One control tick. `height` is given on ticks where the height estimate was due.
    pub fn step(&mut self, att: &AttitudeEst, height: Option<&HeightEst>) -> Output {
        if let Some(h) = height {
            self.height = Some(*h);
        }
        let tick = att.header.tick;
        let m = self.cfg.gains.mission.clone();
        let hv = self.cfg.gains.hover.clone();
        let g = self.cfg.vehicle.gravity;
        let h = self
            .height
            .filter(|h| self.secs(tick, h.header.tick) <= HEIGHT_STALE_S);
        let h_est = h.map(|h| h.height).unwrap_or(0.0);

        // ---- commander
        let t_phase = self.secs(tick, self.sp.phase_tick);
        match self.sp.phase {
            phase::WAIT_CAL if att.valid == 1 => {
                self.sp.yaw = att.euler[2];
                self.sp.position = h.map(|h| h.position).unwrap_or([0.0; 2]);
                self.enter(phase::SPIN_UP, tick);
            }
            phase::SPIN_UP if t_phase >= m.spin_up_s => self.enter(phase::TAKE_OFF, tick),
            phase::TAKE_OFF if t_phase >= m.takeoff_s => self.enter(phase::HOVER, tick),
            phase::HOVER if t_phase >= m.hover_s => self.enter(phase::LAND, tick),
            phase::LAND if self.sp.height <= 0.0 && h_est < 0.03 => self.enter(phase::LANDED, tick),
            _ => {}
        }
        let t_phase = self.secs(tick, self.sp.phase_tick);
        let p = self.sp.phase;
        let (h_des, hdot_des) = match p {
            phase::TAKE_OFF => {
                let r = (t_phase / m.takeoff_s).min(1.0);
                (
                    m.takeoff_height * r,
                    if r < 1.0 {
                        m.takeoff_height / m.takeoff_s
                    } else {
                        0.0
                    },
                )
            }
            phase::HOVER => (m.takeoff_height, 0.0),
            phase::LAND => {
                let hd = m.takeoff_height - m.land_speed * t_phase;
                (hd.max(-0.2), if hd > -0.2 { -m.land_speed } else { 0.0 })
            }
            _ => (0.0, 0.0),
        };
        self.sp.height = h_des;
        self.sp.armed = matches!(
            p,
            phase::SPIN_UP | phase::TAKE_OFF | phase::HOVER | phase::LAND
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
                if he.height > 0.1 && hv.height_ki > 0.0 {
                    self.sp.alt_integral =
                        (self.sp.alt_integral + hv.height_ki * e * TICK_S).clamp(-2.0, 2.0);
                }
                acc[2] = wn * wn * e
                    + 2.0 * hv.height_zeta * wn * (hdot_des - he.vz)
                    + self.sp.alt_integral;
                if he.height > 0.08 {
                    let (s, c) = yaw.sin_cos();
                    let mut a = [
                        -he.v_body[0] / hv.tau_velocity,
                        -he.v_body[1] / hv.tau_velocity,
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
                        let fresh_tick = height.is_some();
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

        // ---- cascaded attitude loop
        let ac = &self.cfg.gains.attitude_control;
        let w = att.rates;
        let mut rates_des = [0.0; 3];
        let mut alpha = [0.0; 3];
        for i in 0..3 {
            let err = if i == 2 {
                wrap(euler_des[i] - att.euler[i])
            } else {
                euler_des[i] - att.euler[i]
            };
            rates_des[i] = err / ac.tau_angle[i];
            alpha[i] = (rates_des[i] - w[i]) / ac.tau_rate[i];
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
        c.step(&att(0, [0.0; 3], [0.0; 3]), Some(&h));
        (c, cfg)
    }

    #[test]
    fn mission_phases_follow_the_timeline() {
        let cfg = StackConfig::defaults();
        let mut c = Controller::new(&cfg);
        let mut not_valid = att(0, [0.0; 3], [0.0; 3]);
        not_valid.valid = 0;
        let o = c.step(&not_valid, None);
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
            let o = c.step(&att(k, [0.0; 3], [0.0; 3]), HEIGHT.due(k).then_some(&h));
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
        // jump to hover: h_des 0.5, estimate 0.4 rising at 0.1 m/s, level
        c.sp.phase = phase::HOVER;
        c.sp.phase_tick = 1;
        let h = HeightEst {
            header: Header::at(5),
            height: 0.4,
            vz: 0.1,
            height_valid: 1,
            ..Default::default()
        };
        c.cfg.gains.hover.height_ki = 0.0;
        let o = c.step(&att(5, [0.0; 3], [0.0; 3]), Some(&h));
        let hv = &cfg.gains.hover;
        let az = hv.height_omega_n.powi(2) * 0.1 - 2.0 * hv.height_zeta * hv.height_omega_n * 0.1;
        let f = cfg.vehicle.mass * (cfg.vehicle.gravity + az);
        assert!((o.thrust_moments.thrust - f).abs() < 1e-12);
        // tilted 20°: thrust divided by cos φ cos θ
        let o = c.step(&att(6, [0.2, 0.1, 0.0], [0.0; 3]), None);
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
        let o = c.step(&att(5, [0.0; 3], [0.0; 3]), Some(&h));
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
        let hv = cfg.gains.hover.clone();
        // estimated 0.2 m ahead (+x) at yaw 0: the integrator grows at e/(τv τp²) per second
        let h = |k| HeightEst {
            header: Header::at(k),
            height: 0.5,
            position: [0.2, 0.0],
            height_valid: 1,
            ..Default::default()
        };
        let mut last = Setpoint::default();
        for k in (5..5 + 500).step_by(5) {
            last = c.step(&att(k, [0.0; 3], [0.0; 3]), Some(&h(k))).setpoint;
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
        let o = c.step(&att(505, [0.0; 3], [0.0; 3]), Some(&h(505)));
        let p_only = -0.2 / (hv.tau_velocity * hv.tau_position) / 9.81;
        assert!(o.attitude_cmd.euler[1] < p_only - 1e-4);
        // a fresh instance resumed from the setpoint continues bit-identically
        let mut r = Controller::resume(&cfg, &o.setpoint, Some(&h(505)));
        for k in (510..600).step_by(5) {
            let a = c.step(&att(k, [0.0; 3], [0.0; 3]), Some(&h(k)));
            let b = r.step(&att(k, [0.0; 3], [0.0; 3]), Some(&h(k)));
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
        let o = c.step(&att(5, [0.05, 0.0, 0.0], w), Some(&h));
        let ac = &cfg.gains.attitude_control;
        let j = cfg.vehicle.inertia;
        let rd = (o.attitude_cmd.euler[0] - 0.05) / ac.tau_angle[0];
        let alpha = (rd - w[0]) / ac.tau_rate[0];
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
        c.step(&att(5, [0.0; 3], [0.0; 3]), Some(&h));
        // 200 ms later with no new estimate: no altitude correction, no tilt
        let o = c.step(&att(105, [0.0; 3], [0.0; 3]), None);
        assert_eq!(o.attitude_cmd.accel, [0.0; 3]);
    }
}
