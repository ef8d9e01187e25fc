//! Mixer: total thrust and body moments → per-motor thrust through the inverse of the allocation
//! matrix derived from the identified geometry, whole-vector desaturation (roll/pitch first, then
//! yaw, then collective), per-motor thrust → Ω = √(T/κ) → PWM through the identified map, scaled
//! by the reference voltage of that map over the battery's filtered voltage (the Crazyflie
//! firmware's battery compensation, `motors.c`: the motors get the voltage the map was
//! identified at).
//!
//! Layout (x forward, y left, z up): rotor 1 (+x,+y), 2 (+x,−y), 3 (−x,−y), 4 (−x,+y);
//! τx = l(f1 − f2 − f3 + f4), τy = l(−f1 − f2 + f3 + f4), τz = k(f1 − f2 + f3 − f4).
//! (The write-up prints +1/k in three rows: a typo — opposite-spinning pairs need opposite signs.)

use ipc_types::*;
use nalgebra::{Matrix4, Vector4};
use quad_config::StackConfig;

#[derive(Debug, Clone)]
pub struct Mixer {
    /// [F, τx, τy, τz] = allocation · f
    pub allocation: Matrix4<f64>,
    /// f = mixer · [F, τx, τy, τz]
    pub mixer: Matrix4<f64>,
    pwm_offset: f64,
    pwm_slope: f64,
    f_min: f64,
    /// Largest per-motor thrust at the battery's present voltage (the map's at full duty, when
    /// the battery is at or above the reference voltage).
    f_max: f64,
    /// The rotor speeds of `f_min` and `f_max` (the lag compensation's range), computed once
    /// for each `f_max`: inverting the thrust curve takes a few Newton steps.
    speed_range: Option<(f64, f64)>,
    /// Supply voltage the PWM map was identified at, V.
    v_ref: f64,
    /// The filtered battery voltage (0 before the first sample), V.
    battery_v: f64,
    clamped: u64,
    cfg: StackConfig,
    /// Tick of the last command received (failsafe ages are measured from it).
    last_cmd_tick: Option<u64>,
    /// The last command was armed and in flight.
    flying: bool,
    last_out: MotorPwm,
    rejected: u64,
    fallback: Fallback,
    /// The motors' lag compensation (None: off, or motors no slower than the target).
    lead: Option<Lead>,
    /// The rotor speeds the motor model expects after the last command, rad/s.
    speed: [f64; 4],
    /// The attitude loops' time constants (the failsafe's levelling law).
    gains: quad_config::AttitudeGains,
}

/// The inverse of the motors' identified first-order lag, per direction: to bring a rotor
/// from its expected speed r towards the target u with time constant τ_t instead of τ_m, the
/// command is c = r + (u − r)·(1 − e^(−Δt/τ_t))/(1 − e^(−Δt/τ_m)), within the motors' range;
/// the model then moves r as the motor does, r ← c + (r − c)·e^(−Δt/τ_m).
#[derive(Debug, Clone, Copy)]
struct Lead {
    /// e^(−Δt/τ) spinning up and down, and the gain (≥ 1) for each.
    decay: [f64; 2],
    gain: [f64; 2],
}

impl Lead {
    fn new(cfg: &StackConfig) -> Option<Lead> {
        let t = cfg.gains.mixer.lag_target_s;
        let v = &cfg.vehicle;
        let taus = [v.motor_tau_up, v.motor_tau_down];
        if t <= 0.0 || taus.iter().all(|m| *m <= t) {
            return None;
        }
        let decay = taus.map(|m| (-TICK_S / m).exp());
        let target = (-TICK_S / t).exp();
        Some(Lead {
            decay,
            gain: decay.map(|d| ((1.0 - target) / (1.0 - d)).max(1.0)),
        })
    }

    /// The command towards `u` from expected speed `r` within `range`; moves `r`.
    fn command(&self, u: f64, r: &mut f64, range: (f64, f64)) -> f64 {
        let d = (u < *r) as usize;
        let c = (*r + (u - *r) * self.gain[d]).clamp(range.0, range.1.max(range.0));
        self.follow(c, r);
        c
    }

    /// Moves the expected speed `r` as the motor moves on a command of speed `c`.
    fn follow(&self, c: f64, r: &mut f64) {
        let d = (c < *r) as usize;
        *r = c + (*r - c) * self.decay[d];
    }
}

/// The attitude the failsafe levels out on: the newest estimate, propagated with the raw gyro
/// (less the bias learnt from the estimates) while the estimate is stale — the sensor frontend
/// or the estimator may be the stage that died.
#[derive(Debug, Clone, Default)]
struct Fallback {
    /// body = rot_t · sensor
    rot_t: [[f64; 3]; 3],
    /// Recent raw body rates by tick (the estimate of a tick arrives after its raw sample).
    raw: std::collections::VecDeque<(u64, [f64; 3])>,
    bias: [f64; 3],
    bias_n: u64,
    /// Roll, pitch at `tick`, and the body rates then.
    angles: [f64; 2],
    rates: [f64; 3],
    tick: Option<u64>,
    /// Tick of the newest estimate the propagation started from.
    att_tick: Option<u64>,
}

impl Fallback {
    fn body(&self, raw: &RawImu) -> [f64; 3] {
        let v = raw.gyro_dps.map(f64::to_radians);
        std::array::from_fn(|i| (0..3).map(|j| self.rot_t[i][j] * v[j]).sum())
    }

    fn propagate(&mut self, upto: u64) {
        let Some(mut t) = self.tick else { return };
        for &(k, w) in self.raw.iter() {
            if k > t && k <= upto {
                let dt = (k - t) as f64 * TICK_S;
                let r: [f64; 3] = std::array::from_fn(|i| w[i] - self.bias[i]);
                self.angles[0] += r[0] * dt;
                self.angles[1] += r[1] * dt;
                self.rates = r;
                t = k;
            }
        }
        self.tick = Some(t);
    }

    fn gyro(&mut self, raw: &RawImu) {
        if raw.validate().is_err() {
            return;
        }
        let w = self.body(raw);
        if self.raw.len() == 32 {
            self.raw.pop_front();
        }
        self.raw.push_back((raw.header.tick, w));
        self.propagate(raw.header.tick);
    }

    fn attitude(&mut self, a: &AttitudeEst) {
        if a.validate().is_err() || a.valid == 0 {
            return;
        }
        let k = a.header.tick;
        if self.att_tick.is_some_and(|t| k <= t) {
            return;
        }
        if let Some(&(_, w)) = self.raw.iter().find(|(t, _)| *t == k) {
            // the estimate's rates are the calibrated gyro: the difference is the bias
            let g = 1.0 / (self.bias_n.min(499) + 1) as f64;
            for i in 0..3 {
                self.bias[i] += g * (w[i] - a.rates[i] - self.bias[i]);
            }
            self.bias_n += 1;
        }
        self.att_tick = Some(k);
        self.angles = [a.euler[0], a.euler[1]];
        self.rates = a.rates;
        self.tick = Some(k);
        let newest = self.raw.back().map(|r| r.0).unwrap_or(k);
        self.propagate(newest);
    }
}

/// What the failsafe does at a given age of the last command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Failsafe {
    /// Fresh enough: nothing to do (the plant keeps the last command).
    Hold,
    /// Older than `hold_s`: level out on the attitude estimate and descend.
    Descend,
    /// Older than `descend_s`: motors off.
    Stop,
}

/// Allocation matrix of the X layout above.
pub fn allocation(l: f64, k: f64) -> Matrix4<f64> {
    Matrix4::new(
        1.0, 1.0, 1.0, 1.0, //
        l, -l, -l, l, //
        -l, -l, l, l, //
        k, -k, k, -k,
    )
}

impl Mixer {
    pub fn new(cfg: &StackConfig) -> Mixer {
        let v = &cfg.vehicle;
        let a = allocation(v.arm_length, v.yaw_torque_ratio);
        let m = a
            .try_inverse()
            .expect("allocation is invertible for l, k > 0");
        Mixer {
            allocation: a,
            mixer: m,
            pwm_offset: v.pwm_offset,
            pwm_slope: v.pwm_slope,
            f_min: v.thrust_of(v.omega_of_pwm(cfg.gains.mixer.pwm_idle)),
            f_max: v.thrust_of(v.omega_of_pwm(255.0)),
            speed_range: None,
            v_ref: v.battery_ref_v,
            battery_v: 0.0,
            clamped: 0,
            cfg: cfg.clone(),
            last_cmd_tick: None,
            flying: false,
            last_out: MotorPwm::default(),
            rejected: 0,
            fallback: Fallback {
                rot_t: std::array::from_fn(|i| std::array::from_fn(|j| v.imu_rotation[j][i])),
                ..Default::default()
            },
            lead: Lead::new(cfg),
            speed: [0.0; 4],
            gains: cfg.attitude_gains(),
        }
    }

    /// A fresh instance that continues from the last published command.
    pub fn resume(cfg: &StackConfig, last: &MotorPwm) -> Mixer {
        let mut m = Mixer::new(cfg);
        m.set_battery_v(last.battery_v);
        m.clamped = last.clamped;
        m.last_cmd_tick = Some(last.header.tick);
        m.flying = last.flags & motor_flags::ARMED != 0;
        m.last_out = *last;
        m.speed = last.rotor_speed;
        m
    }

    /// The failsafe state at tick `now` (judged by the age of the last command).
    pub fn failsafe_state(&self, now: u64) -> Failsafe {
        let Some(t) = self.last_cmd_tick else {
            return Failsafe::Hold;
        };
        let age = now.saturating_sub(t) as f64 * TICK_S;
        let g = &self.cfg.gains.mixer;
        if age <= g.hold_s {
            Failsafe::Hold
        } else if age <= g.descend_s {
            Failsafe::Descend
        } else {
            Failsafe::Stop
        }
    }

    /// Real time: the plant's raw IMU sample of every tick (the failsafe's clock and, when the
    /// estimate goes stale, its gyro).
    pub fn observe_gyro(&mut self, raw: &RawImu) {
        self.fallback.gyro(raw);
    }

    /// Real time: every attitude estimate (what the failsafe levels out on; its difference to
    /// the raw gyro teaches the fallback the gyro's bias).
    pub fn observe_attitude(&mut self, att: &AttitudeEst) {
        self.fallback.attitude(att);
    }

    /// The attitude the failsafe would level out on at `now`: roll, pitch, body rates — the
    /// newest estimate propagated with the raw gyro, if the gyro is fresh.
    pub fn fallback_attitude(&self, now: u64) -> Option<([f64; 2], [f64; 3])> {
        let f = &self.fallback;
        let t = f.tick?;
        f.att_tick?;
        (now.saturating_sub(t) as f64 * TICK_S <= self.cfg.gains.mixer.hold_s)
            .then_some((f.angles, f.rates))
    }

    /// Real time, on every clock tick `now` without a fresh command: when the last command is
    /// older than `hold_s`, the command of the failsafe — levelled out on `attitude` (if it is
    /// fresh; else on the fallback attitude of [`Mixer::observe_gyro`]; else no moments) at
    /// `descend_thrust` of the weight, then, older than `descend_s`, motors off. `None` while
    /// the last command is fresh (or the vehicle was not flying).
    pub fn failsafe(&mut self, now: u64, attitude: Option<&AttitudeEst>) -> Option<MotorPwm> {
        if !self.flying {
            return None;
        }
        let mut out = MotorPwm {
            header: Header::at(now),
            clamped: self.clamped,
            ..Default::default()
        };
        match self.failsafe_state(now) {
            Failsafe::Hold => None,
            Failsafe::Stop => {
                out.flags = motor_flags::STOPPED;
                Some(out)
            }
            Failsafe::Descend => {
                let v = &self.cfg.vehicle;
                let c = self.gains;
                let fresh = attitude.filter(|a| {
                    a.validate().is_ok()
                        && now.saturating_sub(a.header.tick) as f64 * TICK_S
                            <= self.cfg.gains.mixer.hold_s
                });
                // the cascaded law of the controller with a level target
                let level = match fresh {
                    Some(a) => Some(([a.euler[0], a.euler[1]], a.rates)),
                    None => self.fallback_attitude(now),
                };
                let moments = match level {
                    Some((angles, rates)) => std::array::from_fn(|i| {
                        let angle = if i < 2 { angles[i] } else { 0.0 };
                        let rate_des = -angle / c.tau_angle[i];
                        v.inertia[i] * (rate_des - rates[i]) / c.tau_rate[i]
                    }),
                    None => [0.0; 3],
                };
                let thrust = self.cfg.gains.mixer.descend_thrust * v.mass * v.gravity;
                let (f, _) = self.desaturate(thrust, moments);
                out.thrust = f;
                out.flags = motor_flags::ARMED | motor_flags::DESCEND;
                for i in 0..4 {
                    out.pwm[i] = self.pwm_of(i, f[i]).clamp(0.0, 255.0);
                }
                out.rotor_speed = self.speed;
                out.battery_v = self.battery_v;
                out.compensation = self.compensation();
                Some(out)
            }
        }
    }

    /// Per-motor thrusts within [f_min, f_max] that keep the roll/pitch moment exactly when it
    /// fits, giving up yaw first and collective thrust second. Returns (thrusts, saturated).
    pub fn desaturate(&self, thrust: f64, moments: [f64; 3]) -> ([f64; 4], bool) {
        let col = |j: usize| Vector4::from_iterator(self.mixer.column(j).iter().copied());
        let base = col(0) * thrust;
        let rp = col(1) * moments[0] + col(2) * moments[1];
        let yaw = col(3) * moments[2];
        let span = self.f_max - self.f_min;
        let range = |v: &Vector4<f64>| v.max() - v.min();
        let mut diff = rp;
        let mut saturated = false;
        if range(&rp) > span {
            diff = rp * (span / range(&rp));
            saturated = true;
        } else {
            // largest yaw share s in [0, 1] with range(rp + s·yaw) ≤ span (bisection; monotone)
            let (mut lo, mut hi) = (0.0, 1.0);
            if range(&(rp + yaw)) <= span {
                lo = 1.0;
            } else {
                saturated = true;
                for _ in 0..40 {
                    let mid = 0.5 * (lo + hi);
                    if range(&(rp + yaw * mid)) <= span {
                        lo = mid;
                    } else {
                        hi = mid;
                    }
                }
            }
            diff = diff + yaw * lo;
        }
        // shift the collective so that every motor fits
        let mean = base[0];
        let shift_lo = self.f_min - diff.min();
        let shift_hi = self.f_max - diff.max();
        let c = mean.clamp(shift_lo, shift_hi.max(shift_lo));
        if (c - mean).abs() > 1e-15 {
            saturated = true;
        }
        let f = diff.add_scalar(c);
        (
            std::array::from_fn(|i| f[i].clamp(self.f_min, self.f_max)),
            saturated,
        )
    }

    /// The PWM the identified map gives a thrust at the reference voltage (through the
    /// identified thrust curve).
    pub fn pwm_for_thrust(&self, f: f64) -> f64 {
        self.pwm_offset + self.pwm_slope * self.cfg.vehicle.omega_for_thrust(f)
    }

    /// The battery compensation: reference voltage over the filtered battery voltage (1 when
    /// it is off or no voltage was measured yet).
    pub fn compensation(&self) -> f64 {
        if self.cfg.gains.battery.compensation && self.battery_v > 0.0 {
            self.v_ref / self.battery_v
        } else {
            1.0
        }
    }

    /// The PWM that brings motor `i` to thrust `f` on the battery as it is now: through the lag
    /// compensation when there is one (which moves the motor model).
    fn pwm_of(&mut self, i: usize, f: f64) -> f64 {
        let v = &self.cfg.vehicle;
        let u = v.omega_for_thrust(f);
        let w = match &self.lead {
            Some(l) => {
                let range = match self.speed_range {
                    Some(r) => r,
                    None => {
                        let r = (
                            v.omega_for_thrust(self.f_min),
                            v.omega_for_thrust(self.f_max),
                        );
                        self.speed_range = Some(r);
                        r
                    }
                };
                l.command(u, &mut self.speed[i], range)
            }
            None => u,
        };
        (self.pwm_offset + self.pwm_slope * w) * self.compensation()
    }

    /// Sets the filtered battery voltage, and with it the largest thrust the motors can give.
    fn set_battery_v(&mut self, volts: f64) {
        self.battery_v = volts;
        if self.cfg.gains.battery.compensation && volts > 0.0 {
            // full duty on this battery is the map's PWM 255·V/V_ref (at most 255)
            let top = 255.0 * (volts / self.v_ref).min(1.0);
            let v = &self.cfg.vehicle;
            self.f_max = v.thrust_of(v.omega_of_pwm(top)).max(self.f_min);
            self.speed_range = None;
        }
    }

    /// Takes a battery sample into the filtered voltage (a sample that carries nothing or
    /// fails validation is ignored).
    pub fn observe_battery(&mut self, b: &Battery) {
        if b.status != battery_status::VALID || b.validate().is_err() {
            return;
        }
        let v = if self.battery_v == 0.0 {
            b.voltage_v
        } else {
            self.battery_v + self.cfg.gains.battery.filter * (b.voltage_v - self.battery_v)
        };
        self.set_battery_v(v);
    }

    /// One command; `battery` is given on ticks where a battery sample was due.
    pub fn step(&mut self, cmd: &ThrustMoments, battery: Option<&Battery>) -> MotorPwm {
        if let Some(b) = battery {
            self.observe_battery(b);
        }
        let mut out = MotorPwm {
            header: cmd.header,
            battery_v: self.battery_v,
            compensation: self.compensation(),
            ..Default::default()
        };
        if cmd.phase == phase::LANDED {
            out.flags |= motor_flags::MISSION_DONE;
        }
        if cmd.validate().is_err() {
            // a poisoned command: hold the last good output (this tick's stamp), flagged
            self.rejected += 1;
            let mut o = self.last_out;
            o.header = cmd.header;
            o.battery_v = self.battery_v;
            o.flags = (o.flags | motor_flags::HOLD) & !motor_flags::MISSION_DONE;
            o.clamped = self.clamped;
            if let (Some(l), true) = (&self.lead, o.flags & motor_flags::ARMED != 0) {
                // the motors go on towards the held command, and so does their model
                let comp = self.compensation();
                for i in 0..4 {
                    let c = self.cfg.vehicle.omega_of_pwm(o.pwm[i] / comp);
                    l.follow(c, &mut self.speed[i]);
                }
                o.rotor_speed = self.speed;
            }
            return o;
        }
        self.last_cmd_tick = Some(cmd.header.tick);
        self.flying = cmd.armed != 0 && cmd.phase != phase::LANDED;
        let out = self.command(cmd, out);
        self.last_out = out;
        out
    }

    /// Whether the last command had the vehicle armed in flight (the failsafe applies).
    pub fn flying(&self) -> bool {
        self.flying
    }

    /// Commands rejected as invalid (NaN, ±Inf, absurd) since start.
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    fn command(&mut self, cmd: &ThrustMoments, mut out: MotorPwm) -> MotorPwm {
        if cmd.armed == 0 {
            // the rotors stop (spinning down)
            if let Some(l) = &self.lead {
                self.speed = self.speed.map(|r| r * l.decay[1]);
            }
            out.clamped = self.clamped;
            out.rotor_speed = self.speed;
            return out;
        }
        let (f, sat) = self.desaturate(cmd.thrust, cmd.moments);
        out.thrust = f;
        out.flags |= motor_flags::ARMED;
        if sat {
            out.flags |= motor_flags::SATURATED;
        }
        for i in 0..4 {
            let p = self.pwm_of(i, f[i]);
            if !(0.0..=255.0).contains(&p) {
                self.clamped += 1;
            }
            out.pwm[i] = p.clamp(0.0, 255.0);
        }
        out.clamped = self.clamped;
        out.rotor_speed = self.speed;
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The shipped config without the lag compensation: PWM from thrust alone.
    fn unled() -> StackConfig {
        StackConfig::defaults()
            .with_overrides(&["gains.mixer.lag_target_s=0.0".into()])
            .unwrap()
    }

    #[test]
    fn slow_motors_answer_with_the_target_lag_through_the_compensation() {
        // 120 ms motors, spinning down 150 ms, fed the mixer's PWM (a first-order lag of the
        // true motor): a full step from idle stays within the motors' range (and the model
        // follows the motor through it), then steps of ±10 % of the weight reach the new speed
        // as a 25 ms motor would, not in 120 ms
        let cfg = StackConfig::defaults()
            .with_overrides(&[
                "vehicle.motor_tau_up=0.12".into(),
                "vehicle.motor_tau_down=0.15".into(),
            ])
            .unwrap();
        let v = &cfg.vehicle;
        let t_target = cfg.gains.mixer.lag_target_s;
        let mut m = Mixer::new(&cfg);
        let (mut omega, mut k) = (v.omega_of_pwm(cfg.gains.mixer.pwm_idle), 0u64);
        m.speed = [omega; 4];
        // `poisoned`: the ticks whose command is not a number (the mixer holds its last output)
        let mut step_to = |thrust: f64, poisoned: std::ops::Range<usize>, m: &mut Mixer| {
            let mut trace = vec![];
            for j in 0..200 {
                let cmd = ThrustMoments {
                    header: Header::at(k),
                    thrust: if poisoned.contains(&j) {
                        f64::NAN
                    } else {
                        thrust
                    },
                    armed: 1,
                    phase: phase::HOVER,
                    ..Default::default()
                };
                let o = m.step(&cmd, None);
                assert_eq!(o.flags & motor_flags::HOLD != 0, poisoned.contains(&j));
                assert!(o.pwm.iter().all(|p| (0.0..=255.0).contains(p)));
                let c = v.omega_of_pwm(o.pwm[0]);
                let tau = if c >= omega {
                    v.motor_tau_up
                } else {
                    v.motor_tau_down
                };
                omega = c + (omega - c) * (-TICK_S / tau).exp();
                assert!((o.rotor_speed[0] - omega).abs() < 1e-9 * omega);
                trace.push(omega);
                k += 1;
            }
            trace
        };
        let w_of = |f: f64| v.omega_for_thrust(f / 4.0);
        let weight = v.mass * v.gravity;
        let up = step_to(weight, 0..0, &mut m);
        assert!((up[199] - w_of(weight)).abs() < 1e-6 * w_of(weight));
        // one target lag after a step (to a tick): 63 % of the way
        let n = (t_target / TICK_S).round() as usize;
        let check = |trace: &[f64], from: f64, to: f64| {
            let frac = (trace[n - 1] - from) / (to - from);
            assert!((frac - (1.0 - (-1f64).exp())).abs() < 0.03, "{frac}");
            assert!((trace[199] - to).abs() < 1e-6 * to);
        };
        let up = step_to(1.1 * weight, 0..0, &mut m);
        check(&up, w_of(weight), w_of(1.1 * weight));
        // a resumed mixer continues from the published model
        let last = m.last_out;
        let mut r = Mixer::resume(&cfg, &last);
        assert_eq!(r.speed, m.speed);
        let down = step_to(weight, 0..0, &mut r);
        check(&down, w_of(1.1 * weight), w_of(weight));
        // poisoned commands in the middle of a step: the motors go on towards the held output,
        // and the model with them (checked at every tick by `step_to`), then the step completes
        let held = step_to(1.1 * weight, 2..40, &mut r);
        assert!((held[199] - w_of(1.1 * weight)).abs() < 1e-6 * w_of(1.1 * weight));
    }

    #[test]
    fn mixer_times_allocation_is_identity_and_signs_match_geometry() {
        let cfg = StackConfig::defaults();
        let m = Mixer::new(&cfg);
        let i = m.mixer * m.allocation;
        assert!((i - Matrix4::identity()).abs().max() < 1e-12);
        let (l, k) = (cfg.vehicle.arm_length, cfg.vehicle.yaw_torque_ratio);
        // f_i = ¼ (F ± n1/l ± n2/l ± n3/k), sign rows 1:(+,−,+) 2:(−,−,−) 3:(−,+,+) 4:(+,+,−)
        let rows = [
            [1.0, -1.0, 1.0],
            [-1.0, -1.0, -1.0],
            [-1.0, 1.0, 1.0],
            [1.0, 1.0, -1.0],
        ];
        for (r, s) in rows.iter().enumerate() {
            assert!((m.mixer[(r, 0)] - 0.25).abs() < 1e-12);
            assert!((m.mixer[(r, 1)] - 0.25 * s[0] / l).abs() < 1e-9);
            assert!((m.mixer[(r, 2)] - 0.25 * s[1] / l).abs() < 1e-9);
            assert!((m.mixer[(r, 3)] - 0.25 * s[2] / k).abs() < 1e-9);
        }
        // yaw signs alternate: opposite-spinning pairs (the write-up's typo had three equal)
        let yaw: Vec<f64> = (0..4).map(|r| m.mixer[(r, 3)].signum()).collect();
        assert_eq!(yaw.iter().sum::<f64>(), 0.0);
    }

    #[test]
    fn desaturation_keeps_roll_pitch_moment() {
        let cfg = StackConfig::defaults();
        let m = Mixer::new(&cfg);
        // near full thrust, with roll, pitch and a yaw demand beyond the motors' span:
        // collective and yaw give way
        let thrust = 4.0 * m.f_max * 0.97;
        let n = [
            2.0e-4,
            -1.5e-4,
            4.0 * m.f_max * cfg.vehicle.yaw_torque_ratio,
        ];
        let (f, sat) = m.desaturate(thrust, n);
        assert!(sat);
        let out = m.allocation * Vector4::from(f);
        assert!(
            (out[1] - n[0]).abs() < 1e-12 && (out[2] - n[1]).abs() < 1e-12,
            "{out:?}"
        );
        assert!(out[0] < thrust && out[3].abs() < n[2].abs());
        assert!(f
            .iter()
            .all(|x| *x >= m.f_min - 1e-15 && *x <= m.f_max + 1e-15));
        // unsaturated: exact
        let (f, sat) = m.desaturate(0.3, [1e-5, 1e-5, 1e-6]);
        assert!(!sat);
        let out = m.allocation * Vector4::from(f);
        assert!((out[0] - 0.3).abs() < 1e-12 && (out[3] - 1e-6).abs() < 1e-15);
    }

    #[test]
    fn thrust_to_pwm_through_identified_map_and_arming() {
        let cfg = unled();
        let mut m = Mixer::new(&cfg);
        let mut cmd = ThrustMoments {
            thrust: 0.032 * 9.81,
            armed: 0,
            ..Default::default()
        };
        assert_eq!(
            m.step(&cmd, None).pwm,
            [0.0; 4],
            "motors stay off until armed"
        );
        cmd.armed = 1;
        let o = m.step(&cmd, None);
        // through the identified thrust curve (κΩ² times the measured factor)
        let omega = cfg.vehicle.omega_for_thrust(0.032 * 9.81 / 4.0);
        assert!((cfg.vehicle.thrust_of(omega) - 0.032 * 9.81 / 4.0).abs() < 1e-12);
        let pwm = cfg.vehicle.pwm_offset + cfg.vehicle.pwm_slope * omega;
        assert!(
            o.pwm.iter().all(|p| (p - pwm).abs() < 1e-9),
            "{:?} vs {pwm}",
            o.pwm
        );
        assert!(o.flags & motor_flags::ARMED != 0);
        // NaN command: rejected, the last good output held (flagged), never NaN
        cmd.thrust = f64::NAN;
        let held = m.step(&cmd, None);
        assert_eq!(held.pwm, o.pwm);
        assert!(held.flags & motor_flags::HOLD != 0);
        assert_eq!(m.rejected(), 1);
        cmd.thrust = f64::INFINITY;
        assert_eq!(m.step(&cmd, None).pwm, o.pwm);
        // absurd thrust: clamped to 255
        cmd.thrust = 50.0;
        assert!(m.step(&cmd, None).pwm.iter().all(|p| *p <= 255.0));
    }

    fn flying(m: &mut Mixer, tick: u64) -> MotorPwm {
        m.step(
            &ThrustMoments {
                header: Header::at(tick),
                thrust: 0.032 * 9.81,
                armed: 1,
                phase: phase::HOVER,
                ..Default::default()
            },
            None,
        )
    }

    #[test]
    fn failsafe_holds_then_levels_and_descends_then_stops() {
        let cfg = StackConfig::defaults();
        let g = cfg.gains.mixer.clone();
        let mut m = Mixer::new(&cfg);
        assert_eq!(m.failsafe(10, None), None, "not flying: nothing to do");
        let normal = flying(&mut m, 100);
        let ticks = |s: f64| (s / TICK_S).round() as u64;
        // within hold_s: the plant keeps the last command
        assert_eq!(m.failsafe_state(100 + ticks(g.hold_s)), Failsafe::Hold);
        assert_eq!(m.failsafe(100 + ticks(g.hold_s), None), None);
        // older: level out (rolled right → a moment to the left) and descend below hover
        let now = 100 + ticks(g.hold_s) + 1;
        let att = AttitudeEst {
            header: Header::at(now),
            euler: [0.2, 0.0, 0.0],
            valid: 1,
            ..Default::default()
        };
        let d = m.failsafe(now, Some(&att)).expect("descending");
        assert!(d.flags & motor_flags::DESCEND != 0);
        assert_eq!(d.header.tick, now);
        let total: f64 = d.thrust.iter().sum();
        assert!(
            (total - g.descend_thrust * 0.032 * 9.81).abs() < 1e-3 * total,
            "{total}"
        );
        assert!(total < normal.thrust.iter().sum::<f64>());
        let roll = (m.allocation * Vector4::from(d.thrust))[1];
        assert!(roll < 0.0, "levelling moment {roll}");
        // a stale attitude and no gyro: no moments
        let stale = m.failsafe(now + ticks(g.hold_s) + 5, Some(&att)).unwrap();
        let n = m.allocation * Vector4::from(stale.thrust);
        assert!(n[1].abs() < 1e-12 && n[2].abs() < 1e-12);
        // older than descend_s: motors off
        let s = m.failsafe(100 + ticks(g.descend_s) + 1, None).unwrap();
        assert_eq!(s.pwm, [0.0; 4]);
        assert!(s.flags & motor_flags::STOPPED != 0);
        // a fresh command ends the failsafe
        flying(&mut m, 100 + ticks(g.descend_s) + 2);
        assert_eq!(m.failsafe(100 + ticks(g.descend_s) + 3, None), None);
    }

    #[test]
    fn resume_continues_from_last_output() {
        let cfg = StackConfig::defaults();
        let mut a = Mixer::new(&cfg);
        let mut cmd = ThrustMoments {
            thrust: 1.2, // saturates: clamped count grows
            armed: 1,
            phase: phase::HOVER,
            moments: [1e-3, 0.0, 0.0],
            ..Default::default()
        };
        let mut last = MotorPwm::default();
        for k in 0..10 {
            cmd.header = Header::at(k);
            last = a.step(&cmd, None);
        }
        let mut b = Mixer::resume(&cfg, &last);
        for k in 10..20 {
            cmd.header = Header::at(k);
            assert_eq!(a.step(&cmd, None), b.step(&cmd, None));
        }
        assert_eq!(a.failsafe(200, None), b.failsafe(200, None));
    }

    #[test]
    fn failsafe_levels_out_on_the_gyro_when_the_estimate_is_stale() {
        let cfg = StackConfig::defaults();
        let hold = (cfg.gains.mixer.hold_s / TICK_S).round() as u64;
        let mut m = Mixer::new(&cfg);
        flying(&mut m, 100);
        // estimates with a gyro bias of 0.01 rad/s on x: raw = calibrated + bias
        let bias = 0.01;
        let raw = |k: u64, wx: f64| RawImu {
            header: Header::at(k),
            gyro_dps: [(wx + bias).to_degrees(), 0.0, 0.0],
            ..Default::default()
        };
        for k in 1..=600 {
            m.observe_gyro(&raw(k, 0.0));
            m.observe_attitude(&AttitudeEst {
                header: Header::at(k),
                euler: [0.0; 3],
                valid: 1,
                ..Default::default()
            });
        }
        // the estimator dies; the vehicle rolls right at 0.5 rad/s for 0.1 s
        for k in 601..=650 {
            m.observe_gyro(&raw(k, 0.5));
        }
        let (angles, rates) = m.fallback_attitude(650).expect("gyro fresh");
        assert!((angles[0] - 0.05).abs() < 2e-3, "{angles:?}"); // bias learnt and removed
        assert!((rates[0] - 0.5).abs() < 1e-3, "{rates:?}");
        let d = m.failsafe(650, None).expect("descending");
        let roll = (m.allocation * Vector4::from(d.thrust))[1];
        assert!(roll < 0.0, "moment against the roll: {roll}");
        // no gyro either: no moments
        let mut m2 = Mixer::new(&cfg);
        flying(&mut m2, 100);
        let d = m2.failsafe(100 + hold + 1, None).unwrap();
        assert!((m2.allocation * Vector4::from(d.thrust))[1].abs() < 1e-12);
    }

    fn battery(v: f64) -> Battery {
        Battery {
            header: Header::at(0),
            voltage_v: v,
            status: battery_status::VALID,
        }
    }

    #[test]
    fn battery_compensation_scales_pwm_by_the_reference_over_the_filtered_voltage() {
        let cfg = unled();
        let v_ref = cfg.vehicle.battery_ref_v;
        let mut m = Mixer::new(&cfg);
        let cmd = ThrustMoments {
            header: Header::at(1),
            thrust: 0.3,
            armed: 1,
            phase: phase::HOVER,
            ..Default::default()
        };
        let plain = m.step(&cmd, None);
        assert_eq!(plain.compensation, 1.0, "no voltage measured yet");
        // the first sample sets the filter; later ones move it by `filter`
        let o = m.step(&cmd, Some(&battery(3.6)));
        assert_eq!(o.battery_v, 3.6);
        for i in 0..4 {
            assert!((o.pwm[i] - plain.pwm[i] * v_ref / 3.6).abs() < 1e-9);
        }
        let o = m.step(&cmd, Some(&battery(3.4)));
        let f = cfg.gains.battery.filter;
        assert!((o.battery_v - (3.6 + f * (3.4 - 3.6))).abs() < 1e-12);
        // a sample that carries nothing is ignored
        let silent = Battery {
            status: battery_status::NO_DATA,
            voltage_v: 0.0,
            ..battery(0.0)
        };
        assert_eq!(m.step(&cmd, Some(&silent)).battery_v, o.battery_v);
        // the largest thrust falls with the voltage: full duty is PWM 255·V/V_ref of the map
        let top = 255.0 * o.battery_v / v_ref;
        let om = (top - cfg.vehicle.pwm_offset) / cfg.vehicle.pwm_slope;
        assert!((m.f_max - cfg.vehicle.thrust_of(om)).abs() < 1e-12);
        // the state lives in the output: a resumed mixer compensates the same
        let mut r = Mixer::resume(&cfg, &o);
        let cmd2 = ThrustMoments {
            header: Header::at(3),
            ..cmd
        };
        assert_eq!(r.step(&cmd2, None), m.step(&cmd2, None));
        // off: the map's PWM as identified
        let off = cfg
            .with_overrides(&["battery.compensation=false".into()])
            .unwrap();
        let mut m = Mixer::new(&off);
        assert_eq!(m.step(&cmd, Some(&battery(3.3))).pwm, plain.pwm);
    }

    #[test]
    fn a_measured_thrust_loss_at_high_throttle_is_inverted_exactly() {
        let mut cfg = StackConfig::defaults();
        // 20 % less thrust than κΩ² at 2200 rad/s, none at hover speed
        cfg.vehicle.thrust_factor = vec![[1400.0, 1.0], [2200.0, 0.8]];
        let m = Mixer::new(&cfg);
        for om in [500.0, 1400.0, 1800.0, 2100.0, 2300.0] {
            let t = cfg.vehicle.thrust_of(om);
            let pwm = m.pwm_for_thrust(t);
            let back = cfg.vehicle.omega_of_pwm(pwm);
            assert!((back - om).abs() < 1e-6 * om, "{om}: {back}");
        }
        // the largest thrust is the curve's at full PWM
        let top = cfg.vehicle.omega_of_pwm(255.0);
        assert!(
            (m.f_max - cfg.vehicle.kappa * top * top * cfg.vehicle.factor_at(top)).abs() < 1e-15
        );
        assert!(m.f_max < StackConfig::defaults().vehicle.thrust_of(top));
    }
}
