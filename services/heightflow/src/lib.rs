//! Height and horizontal-velocity estimator.
//!
//! * height: tilt-corrected range h = d·cos φ·cos θ, fused by a predictor–corrector with weight
//!   `height_mix` on each new measurement; vertical velocity from successive measurements, same
//!   weight;
//! * horizontal velocity from optical flow with rotation compensation (rates averaged over the
//!   flow window) and height scaling: v_bx = (ω_y − σ1)·Δ, v_by = (−ω_x − σ2)·Δ,
//!   Δ = h/(cos φ cos θ), mixed with weight `flow_mix` on each new measurement,
//!   v = (1 − mix)·v + mix·v_meas (the write-up's framework's form, as `height_mix`). The
//!   compensating rate is the calibrated gyro by default (`height_flow.flow_rotation = "gyro"`,
//!   [`Compensation::Gyro`], the write-up's formula). The alternative, the rate of change of the
//!   attitude estimate ([`Compensation::Attitude`]), sums over a window to the change of a
//!   bounded angle and so carries no gyro bias — it held a hover when the plant's gyro bias
//!   drifted after calibration — but in accelerated flight the filter's accelerometer correction
//!   reads as a false rotation (4.4× the gyro's error when manoeuvring, phase-5 experiment);
//!   with a constant turn-on bias calibrated away both hold 600 s in 20/20 seeds;
//! * invalid, too-low, out-of-range, saturated and stale (older than `max_age_s`) samples are
//!   rejected and counted; so are flow samples below `min_squal` quality, flow outliers
//!   (|counts| ≥ `flow_outlier_counts` on an axis: the Crazyflie driver's rule) and range
//!   measurements further than `range_gate_m` from the predicted height (an innovation gate
//!   that re-acquires after `range_gate_reacquire` in a row: then the floor really moved);
//! * with no flow for longer than `max_age_s` the horizontal velocity fades with the time
//!   constant `flow_loss_decay_s` while the position dead-reckons on it;
//! * dead-reckoned horizontal position (world frame, rotated by the yaw estimate).
//!
//! Steps on every attitude sample; publishes on ticks where range or flow was sampled.

use ipc_types::*;
use quad_config::{HeightFlow as Cfg, StackConfig};

/// What rotation rate is subtracted from the optical flow.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compensation {
    /// None: rotation reads as velocity (the write-up's "without" case).
    None,
    /// The calibrated gyro, as in the write-up's formula. A residual gyro bias b becomes a
    /// velocity bias b·Δ (10 mm/s for 0.02 rad/s at 0.5 m), which dead reckoning integrates.
    Gyro,
    /// The rate of change of the attitude estimate, per tick
    /// ω + ρ/((1 − ρ)·dt)·(θ_acc − θ) for the complementary filter θ' = (1 − ρ)(θ + ω dt) + ρ θ_acc
    /// (exactly (θ_k − θ_{k−1})/dt, recovered from tick k's published estimate alone). Over a
    /// flow window it sums to the change of the estimated angle: the same high-frequency
    /// rotation as the gyro, with no bias (`flow_rotation = "attitude"`).
    Attitude,
}

/// Per-tick rotation rates (roll, pitch) to subtract from the flow, for `comp`.
pub fn compensation_rates(comp: Compensation, att: &AttitudeEst, dt: f64) -> [f64; 2] {
    match comp {
        Compensation::None => [0.0; 2],
        Compensation::Gyro => [att.rates[0], att.rates[1]],
        Compensation::Attitude => {
            let rho = att.rho;
            if att.valid == 1 && att.mode == 1 && rho > 0.0 && rho < 1.0 && dt > 0.0 {
                let k = rho / ((1.0 - rho) * dt);
                std::array::from_fn(|i| att.rates[i] + k * (att.accel_angles[i] - att.euler[i]))
            } else {
                [att.rates[0], att.rates[1]]
            }
        }
    }
}

#[derive(Debug, Clone)]
pub struct Estimator {
    cfg: Cfg,
    comp: Compensation,
    out: HeightEst,
    gyro_sum: [f64; 2],
    gyro_n: u32,
    /// The compensating rates summed over each of the last flow sample periods (sum, count),
    /// newest at `periods_head`: a frame spanning several periods is compensated over all of them.
    periods: [([f64; 2], u32); PERIODS],
    periods_head: usize,
    last_tick: Option<u64>,
}

/// Flow sample periods the rotation compensation can span (a plant's `flow.frame_every` ≤ this).
pub const PERIODS: usize = 16;

/// Is a sample taken at `sample` no older than `max_age` seconds at tick `now`?
fn fresh(max_age: f64, now: u64, sample: u64) -> bool {
    now >= sample && (now - sample) as f64 * TICK_S <= max_age + 1e-9
}

impl Estimator {
    pub fn new(cfg: &StackConfig) -> Estimator {
        let hf = &cfg.gains.height_flow;
        let comp = match (hf.gyro_compensation, hf.flow_rotation) {
            (false, _) => Compensation::None,
            (true, quad_config::FlowRotation::Gyro) => Compensation::Gyro,
            (true, quad_config::FlowRotation::Attitude) => Compensation::Attitude,
        };
        Estimator {
            cfg: cfg.gains.height_flow.clone(),
            comp,
            out: HeightEst::default(),
            gyro_sum: [0.0; 2],
            gyro_n: 0,
            periods: [([0.0; 2], 0); PERIODS],
            periods_head: 0,
            last_tick: None,
        }
    }

    /// A fresh instance that continues from the last published output.
    pub fn resume(cfg: &StackConfig, last: &HeightEst) -> Estimator {
        let mut e = Estimator::new(cfg);
        e.out = *last;
        e.last_tick = Some(last.header.tick);
        e
    }

    /// The same estimator with another rotation compensation (experiments compare them).
    pub fn with_compensation(mut self, comp: Compensation) -> Estimator {
        self.comp = comp;
        self
    }

    pub fn compensation(&self) -> Compensation {
        self.comp
    }

    pub fn state(&self) -> &HeightEst {
        &self.out
    }

    /// One tick: `att` is this tick's attitude; `range`/`flow` are given on ticks they were due
    /// (and arrived). Returns the estimate on ticks where [`HEIGHT`] is due.
    pub fn step(
        &mut self,
        att: &AttitudeEst,
        range: Option<&Range>,
        flow: Option<&Flow>,
    ) -> Option<HeightEst> {
        let tick = att.header.tick;
        let dt = match self.last_tick {
            Some(t) if tick > t => (tick - t) as f64 * TICK_S,
            Some(_) => 0.0,
            None => TICK_S,
        };
        self.last_tick = Some(tick);
        let c = self.cfg.clone();
        let (roll, pitch, yaw) = (att.euler[0], att.euler[1], att.euler[2]);
        let tilt_cos = roll.cos() * pitch.cos();
        let o = &mut self.out;

        // predict (with no flow for a while the velocity fades: dead reckoning on it)
        o.height = (o.height + o.vz * dt).max(0.0);
        if o.last_flow_tick > 0
            && tick.saturating_sub(o.last_flow_tick) as f64 * TICK_S > c.max_age_s
        {
            let fade = (-dt / c.flow_loss_decay_s).exp();
            o.v_body = o.v_body.map(|v| v * fade);
        }
        let (s, cy) = yaw.sin_cos();
        o.position[0] += (cy * o.v_body[0] - s * o.v_body[1]) * dt;
        o.position[1] += (s * o.v_body[0] + cy * o.v_body[1]) * dt;
        let w = compensation_rates(self.comp, att, if dt > 0.0 { dt } else { TICK_S });
        self.gyro_sum[0] += w[0];
        self.gyro_sum[1] += w[1];
        self.gyro_n += 1;

        if let Some(r) = range {
            let ok = r.status == range_status::VALID
                && r.validate().is_ok()
                && r.distance_m >= c.range_min
                && r.distance_m <= c.range_max
                && tilt_cos >= c.min_tilt_cos
                && fresh(c.max_age_s, tick, r.header.tick);
            let h_meas = if c.tilt_correction {
                r.distance_m * tilt_cos
            } else {
                r.distance_m
            };
            // the innovation gate (once a height is established)
            let gated = ok && o.height_valid == 1 && (h_meas - o.height).abs() > c.range_gate_m;
            let ok = if gated {
                o.range_gate_run += 1;
                if o.range_gate_run >= c.range_gate_reacquire {
                    // that many in a row: the floor moved; take it as the new height
                    o.range_gate_run = 0;
                    o.height_valid = 0;
                    true
                } else {
                    o.range_outliers += 1;
                    false
                }
            } else {
                if ok {
                    o.range_gate_run = 0;
                }
                ok
            };
            if ok {
                if o.height_valid == 0 {
                    o.height = h_meas;
                    o.vz = 0.0;
                    o.height_valid = 1;
                } else {
                    let w = c.height_mix;
                    let gap =
                        (r.header.tick.saturating_sub(o.last_range_tick)).max(1) as f64 * TICK_S;
                    let vz_meas = (h_meas - o.h_meas) / gap;
                    o.height = (1.0 - w) * o.height + w * h_meas;
                    o.vz = (1.0 - w) * o.vz + w * vz_meas;
                }
                o.h_meas = h_meas;
                o.last_range_tick = r.header.tick;
            } else {
                o.range_rejected += 1;
            }
            o.range_raw = r.distance_m;
        }

        if let Some(f) = flow {
            let outlier = f
                .counts
                .iter()
                .any(|n| n.abs() as f64 >= c.flow_outlier_counts);
            if f.valid == 1 && outlier {
                o.flow_outliers += 1;
            }
            if f.valid == 1 {
                o.flow_squal = f.squal;
            }
            let ok = f.valid == 1
                && !outlier
                && f.squal as f64 >= c.min_squal
                && f.validate().is_ok()
                && f.flow_rad_s.iter().all(|x| x.abs() < c.flow_saturation)
                && o.height_valid == 1
                && o.height >= c.flow_min_height
                && tilt_cos >= c.min_tilt_cos
                && fresh(c.max_age_s, tick, f.header.tick);
            self.periods_head = (self.periods_head + 1) % PERIODS;
            self.periods[self.periods_head] = (self.gyro_sum, self.gyro_n);
            self.gyro_sum = [0.0; 2];
            self.gyro_n = 0;
            // the rates over the sample's window: the periods it spans, newest first
            let spans =
                ((f.window_s / (TICK_S * FLOW.divider as f64)).round() as usize).clamp(1, PERIODS);
            let (mut sum, mut n) = ([0.0; 2], 0u32);
            for k in 0..spans {
                let (s, c) = self.periods[(self.periods_head + PERIODS - k) % PERIODS];
                sum = [sum[0] + s[0], sum[1] + s[1]];
                n += c;
            }
            let n = n.max(1) as f64;
            let (wx, wy) = (sum[0] / n, sum[1] / n);
            if ok {
                let delta = o.height / tilt_cos;
                let meas = [
                    (wy - f.flow_rad_s[0]) * delta,
                    (-wx - f.flow_rad_s[1]) * delta,
                ];
                let mix = c.flow_mix;
                for i in 0..2 {
                    o.v_body[i] = (1.0 - mix) * o.v_body[i] + mix * meas[i];
                }
                o.v_flow_meas = meas;
                o.last_flow_tick = f.header.tick;
            } else {
                o.flow_rejected += 1;
                if o.height < c.flow_min_height {
                    // too low for flow: on or near the floor, where the vehicle is not translating
                    let keep = 1.0 - c.flow_mix;
                    o.v_body = o.v_body.map(|v| keep * v);
                }
            }
        }
        o.header = att.header;
        HEIGHT.due(tick).then_some(*o)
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
    fn range(tick: u64, d: f64) -> Range {
        Range {
            header: Header::at(tick),
            distance_m: d,
            status: range_status::VALID,
        }
    }
    fn flow(tick: u64, s: [f64; 2]) -> Flow {
        Flow {
            header: Header::at(tick),
            flow_rad_s: s,
            window_s: 0.01,
            counts: [0; 2],
            valid: 1,
            squal: 150,
        }
    }

    /// Runs `ticks` ticks of a constant situation, feeding range and flow when due.
    fn run(
        e: &mut Estimator,
        ticks: u64,
        euler: [f64; 3],
        rates: [f64; 3],
        d: f64,
        s: [f64; 2],
    ) -> HeightEst {
        let mut last = None;
        for k in 0..ticks {
            let r = RANGE.due(k).then(|| range(k, d));
            let f = FLOW.due(k).then(|| flow(k, s));
            if let Some(o) = e.step(&att(k, euler, rates), r.as_ref(), f.as_ref()) {
                last = Some(o);
            }
        }
        last.unwrap()
    }

    #[test]
    fn tilt_correction_recovers_height() {
        let cfg = StackConfig::defaults();
        let mut e = Estimator::new(&cfg);
        let (r, p) = (0.3f64, -0.2f64);
        let h = 0.5;
        let d = h / (r.cos() * p.cos());
        let o = run(&mut e, 500, [r, p, 0.0], [0.0; 3], d, [0.0; 2]);
        assert!((o.height - h).abs() < 1e-9, "{}", o.height);
        assert!(o.vz.abs() < 1e-9);
        // without the correction the slant range is taken as height
        let mut c2 = cfg.clone();
        c2.gains.height_flow.tilt_correction = false;
        let o = run(
            &mut Estimator::new(&c2),
            500,
            [r, p, 0.0],
            [0.0; 3],
            d,
            [0.0; 2],
        );
        assert!((o.height - d).abs() < 1e-9);
    }

    #[test]
    fn pure_rotation_over_floor_gives_zero_velocity() {
        // rotating at ω_y = 0.5 rad/s, still: the sensor sees σ1 = ω_y, σ2 = −ω_x
        let cfg = StackConfig::defaults();
        let w = [-0.3, 0.5, 0.0];
        let o = run(
            &mut Estimator::new(&cfg),
            500,
            [0.0; 3],
            w,
            0.5,
            [w[1], -w[0]],
        );
        assert!(
            o.v_body[0].abs() < 1e-12 && o.v_body[1].abs() < 1e-12,
            "{:?}",
            o.v_body
        );
        // without gyro compensation the rotation reads as velocity
        let mut c2 = cfg.clone();
        c2.gains.height_flow.gyro_compensation = false;
        let o = run(
            &mut Estimator::new(&c2),
            500,
            [0.0; 3],
            w,
            0.5,
            [w[1], -w[0]],
        );
        assert!((o.v_body[0] + 0.25).abs() < 1e-6, "{:?}", o.v_body);
    }

    /// A still vehicle over the floor whose gyro reads a bias `b` on the pitch axis; the attitude
    /// estimate is the complementary filter (ρ) of that gyro and a level accelerometer. Returns
    /// the velocity estimate after `secs`.
    fn biased_gyro_hover(comp: Compensation, b: f64, secs: f64) -> HeightEst {
        let cfg = StackConfig::defaults();
        let mut e = Estimator::new(&cfg).with_compensation(comp);
        let rho = 0.01;
        let mut theta = 0.0;
        let mut last = None;
        for k in 0..(secs / TICK_S) as u64 {
            theta = (1.0 - rho) * (theta + b * TICK_S) + rho * 0.0;
            let a = AttitudeEst {
                header: Header::at(k),
                euler: [0.0, theta, 0.0],
                rates: [0.0, b, 0.0],
                accel_angles: [0.0, 0.0],
                rho,
                mode: 1,
                valid: 1,
            };
            let r = RANGE.due(k).then(|| range(k, 0.5));
            let f = FLOW.due(k).then(|| flow(k, [0.0; 2]));
            if let Some(o) = e.step(&a, r.as_ref(), f.as_ref()) {
                last = Some(o);
            }
        }
        last.unwrap()
    }

    #[test]
    fn attitude_rate_compensation_removes_gyro_bias() {
        // the write-up's gyro formula turns a 0.02 rad/s bias into 0.02 · 0.5 m = 10 mm/s
        let g = biased_gyro_hover(Compensation::Gyro, 0.02, 20.0);
        assert!((g.v_body[0] - 0.01).abs() < 1e-4, "{:?}", g.v_body);
        assert!(g.position[0] > 0.15, "drifts {:?}", g.position);
        // the attitude-rate compensation sees the bounded angle change only
        let a = biased_gyro_hover(Compensation::Attitude, 0.02, 20.0);
        assert!(a.v_body[0].abs() < 1e-6, "{:?}", a.v_body);
        // the dead-reckoned position moves by Δ times the filter's steady angle offset only
        let offset = 0.5 * 0.02 * TICK_S * 0.99 / 0.01;
        assert!(a.position[0].abs() < 1.5 * offset, "{:?}", a.position);
    }

    #[test]
    fn attitude_rate_compensation_follows_fast_rotation() {
        // still vehicle rocking in pitch at 2 Hz, estimate = truth (the accelerometer agrees):
        // the per-tick attitude rate equals the angle's change, the flow is pure rotation
        let cfg = StackConfig::defaults();
        assert_eq!(Estimator::new(&cfg).compensation(), Compensation::Gyro);
        let mut e = Estimator::new(&cfg).with_compensation(Compensation::Attitude);
        let rho = 0.01;
        let w = 2.0 * std::f64::consts::TAU;
        let amp = 0.2;
        let mut worst: f64 = 0.0;
        let mut theta_prev = 0.0;
        for k in 1..2000u64 {
            let t = k as f64 * TICK_S;
            let theta = amp * (w * t).sin();
            // rates such that the filter with accel = truth reproduces theta exactly
            let rate = (theta - rho * theta) / ((1.0 - rho) * TICK_S) - theta_prev / TICK_S;
            theta_prev = theta;
            let a = AttitudeEst {
                header: Header::at(k),
                euler: [0.0, theta, 0.0],
                rates: [0.0, rate, 0.0],
                accel_angles: [0.0, theta],
                rho,
                mode: 1,
                valid: 1,
            };
            let r = RANGE.due(k).then(|| range(k, 0.5 / theta.cos()));
            // the sensor's flow over the window: the angle change / window (σ1 = ω_y)
            let f = FLOW.due(k).then(|| {
                let t0 = (k - 5) as f64 * TICK_S;
                flow(k, [(theta - amp * (w * t0).sin()) / 0.01, 0.0])
            });
            if let Some(o) = e.step(&a, r.as_ref(), f.as_ref()) {
                if k > 500 {
                    worst = worst.max(o.v_flow_meas[0].abs());
                }
            }
        }
        assert!(worst < 1e-9, "rotation leaks into velocity: {worst}");
    }

    /// A sensor imaging slower than its topic: a frame every 6 samples spans 6 sample periods
    /// (`window_s`), and the rotation it saw is the rate averaged over all of them.
    #[test]
    fn a_frame_over_several_periods_is_compensated_over_all_of_them() {
        let cfg = StackConfig::defaults();
        let mut e = Estimator::new(&cfg);
        let rate = |k: u64| 0.5 + 0.4 * (std::f64::consts::TAU * 3.0 * k as f64 * TICK_S).sin();
        let span = 6 * FLOW.divider;
        let (mut frames, mut worst, mut naive): (u32, f64, f64) = (0, 0.0, 0.0);
        for k in 0..3000u64 {
            let r = RANGE.due(k).then(|| range(k, 0.5));
            let f = FLOW.due(k).then(|| {
                if k < span || (k / FLOW.divider) % 6 != 0 {
                    // between frames: no motion reported
                    return Flow {
                        header: Header::at(k),
                        window_s: 0.01,
                        ..Default::default()
                    };
                }
                // still over the floor: the frame sees the rotation of its window (σ1 = ω_y)
                let mean = |n: u64| (k + 1 - n..=k).map(rate).sum::<f64>() / n as f64;
                // compensated over its last period alone, the frame would read this velocity
                naive = naive.max(((mean(FLOW.divider) - mean(span)) * 0.5).abs());
                Flow {
                    window_s: 0.06,
                    ..flow(k, [mean(span), 0.0])
                }
            });
            let is_frame = f.is_some_and(|f| f.valid == 1);
            let o = e.step(
                &att(k, [0.0; 3], [0.0, rate(k), 0.0]),
                r.as_ref(),
                f.as_ref(),
            );
            if let (true, Some(o)) = (is_frame && k > 500, o) {
                frames += 1;
                worst = worst.max(o.v_flow_meas[0].abs());
            }
        }
        assert!(frames > 40 && naive > 0.05, "{frames} frames, {naive} m/s");
        assert!(worst < 1e-12, "rotation leaks into velocity: {worst}");
    }

    #[test]
    fn translation_is_height_scaled() {
        // v_bx = 0.2 m/s at 0.5 m: σ1 = −v/Δ = −0.4 rad/s
        let cfg = StackConfig::defaults();
        let o = run(
            &mut Estimator::new(&cfg),
            1000,
            [0.0; 3],
            [0.0; 3],
            0.5,
            [-0.4, 0.2],
        );
        assert!(
            (o.v_body[0] - 0.2).abs() < 1e-9 && (o.v_body[1] + 0.1).abs() < 1e-9,
            "{:?}",
            o.v_body
        );
        // dead-reckoned over 2 s, with the smoothing's lag
        assert!((o.position[0] - 0.4).abs() < 0.02, "{:?}", o.position);
    }

    #[test]
    fn bad_samples_are_rejected_and_counted() {
        let cfg = StackConfig::defaults();
        let mut e = Estimator::new(&cfg);
        run(&mut e, 100, [0.0; 3], [0.0; 3], 0.5, [0.0; 2]);
        let before = *e.state();
        let k = 100;
        // NaN, too low, out of range, stale
        for r in [
            range(k, f64::NAN),
            range(k, 0.01),
            range(k, 9.0),
            range(k - 50, 0.7),
        ] {
            e.step(&att(k, [0.0; 3], [0.0; 3]), Some(&r), None);
        }
        let mut bad = range(k, 0.7);
        bad.status = range_status::OUT_OF_RANGE;
        e.step(&att(k, [0.0; 3], [0.0; 3]), Some(&bad), None);
        let s = e.state();
        assert_eq!(s.range_rejected - before.range_rejected, 5);
        assert!((s.height - 0.5).abs() < 1e-6, "held {}", s.height);
        let mut f = flow(k, [f64::INFINITY, 0.0]);
        e.step(&att(k, [0.0; 3], [0.0; 3]), None, Some(&f));
        f = flow(k, [9.0, 0.0]);
        e.step(&att(k, [0.0; 3], [0.0; 3]), None, Some(&f));
        assert_eq!(e.state().flow_rejected - before.flow_rejected, 2);
        assert_eq!(e.state().v_body, before.v_body);
    }

    #[test]
    fn resume_is_seamless() {
        let cfg = StackConfig::defaults();
        let mut a = Estimator::new(&cfg);
        let mut last = None;
        for k in 0..100 {
            let r = RANGE.due(k).then(|| range(k, 0.3 + k as f64 * 1e-3));
            let f = FLOW.due(k).then(|| flow(k, [0.1, 0.0]));
            if let Some(o) = a.step(&att(k, [0.0; 3], [0.0; 3]), r.as_ref(), f.as_ref()) {
                last = Some(o);
            }
        }
        // resume right after a published tick (k = 95 was the last due tick)
        let mut b = Estimator::resume(&cfg, &last.unwrap());
        for k in 100..200 {
            let r = RANGE.due(k).then(|| range(k, 0.3 + k as f64 * 1e-3));
            let f = FLOW.due(k).then(|| flow(k, [0.1, 0.0]));
            let x = a.step(&att(k, [0.0; 3], [0.0; 3]), r.as_ref(), f.as_ref());
            let y = b.step(&att(k, [0.0; 3], [0.0; 3]), r.as_ref(), f.as_ref());
            if k >= 105 {
                assert_eq!(x.map(|o| o.height), y.map(|o| o.height));
            }
        }
    }

    #[test]
    fn low_quality_and_outlier_flow_is_rejected_and_counted() {
        let cfg = StackConfig::defaults();
        let hf = &cfg.gains.height_flow;
        let mut e = Estimator::new(&cfg);
        run(&mut e, 100, [0.0; 3], [0.0; 3], 0.5, [0.0; 2]);
        let before = *e.state();
        let k = 100;
        let mut poor = flow(k, [-1.0, 0.0]);
        poor.squal = hf.min_squal as u64 - 1;
        e.step(&att(k, [0.0; 3], [0.0; 3]), None, Some(&poor));
        assert_eq!(
            e.state().flow_squal,
            poor.squal,
            "the quality seen is reported"
        );
        let mut burst = flow(k, [-1.0, 0.0]);
        burst.counts = [-(hf.flow_outlier_counts as i64), 0];
        e.step(&att(k, [0.0; 3], [0.0; 3]), None, Some(&burst));
        let s = e.state();
        assert_eq!(s.flow_rejected - before.flow_rejected, 2);
        assert_eq!(s.flow_outliers - before.flow_outliers, 1);
        assert_eq!(s.v_body, before.v_body, "neither moved the velocity");
        // just above the quality threshold and below the outlier size: taken
        let mut fine = flow(k, [-1.0, 0.0]);
        fine.squal = hf.min_squal as u64;
        fine.counts = [-(hf.flow_outlier_counts as i64) + 1, 0];
        e.step(&att(k, [0.0; 3], [0.0; 3]), None, Some(&fine));
        assert!(e.state().v_body[0] > 0.1);
    }

    #[test]
    fn the_range_gate_drops_a_spike_and_reacquires_a_step() {
        let cfg = StackConfig::defaults();
        let hf = cfg.gains.height_flow.clone();
        let mut e = Estimator::new(&cfg);
        run(&mut e, 200, [0.0; 3], [0.0; 3], 0.5, [0.0; 2]);
        // one reading 1 m off (an object passing under): rejected, the height holds
        let spike = range(200, 1.5);
        e.step(&att(200, [0.0; 3], [0.0; 3]), Some(&spike), None);
        let s = *e.state();
        assert!((s.height - 0.5).abs() < 1e-6 && s.range_outliers == 1 && s.range_gate_run == 1);
        // a good reading resets the run
        e.step(&att(210, [0.0; 3], [0.0; 3]), Some(&range(210, 0.5)), None);
        assert_eq!(e.state().range_gate_run, 0);
        // the vehicle flies over a 0.4 m high table: after `range_gate_reacquire` readings in a
        // row the new height is taken at once
        let mut k = 220;
        for i in 0..hf.range_gate_reacquire {
            e.step(&att(k, [0.0; 3], [0.0; 3]), Some(&range(k, 0.1)), None);
            let h = e.state().height;
            if i + 1 < hf.range_gate_reacquire {
                assert!((h - 0.5).abs() < 0.01, "held at reading {i}: {h}");
            } else {
                assert!((h - 0.1).abs() < 1e-9, "re-acquired: {h}");
            }
            k += 10;
        }
        assert_eq!(e.state().range_outliers, hf.range_gate_reacquire);
    }

    #[test]
    fn without_flow_the_velocity_fades_and_the_position_dead_reckons() {
        let cfg = StackConfig::defaults();
        let hf = cfg.gains.height_flow.clone();
        let mut e = Estimator::new(&cfg);
        let o = run(&mut e, 1000, [0.0; 3], [0.0; 3], 0.5, [-0.4, 0.0]);
        assert!((o.v_body[0] - 0.2).abs() < 1e-9);
        let (p0, last) = (o.position[0], o.last_flow_tick);
        // one second without flow (range only)
        let mut out = o;
        for k in 1000..1500 {
            let r = RANGE.due(k).then(|| range(k, 0.5));
            if let Some(x) = e.step(&att(k, [0.0; 3], [0.0; 3]), r.as_ref(), None) {
                out = x;
            }
        }
        let quiet_s = (out.header.tick - last) as f64 * TICK_S - hf.max_age_s;
        let want = 0.2 * (-quiet_s / hf.flow_loss_decay_s).exp();
        assert!(
            (out.v_body[0] / want - 1.0).abs() < 0.02,
            "{} vs {want}",
            out.v_body[0]
        );
        // the position went on, on the fading velocity
        let moved = out.position[0] - p0;
        assert!(moved > 0.05 && moved < 0.2 * 1.0, "{moved}");
    }
}
