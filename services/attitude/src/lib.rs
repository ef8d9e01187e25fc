//! Attitude estimator: gyro-only integration, or the complementary filter of the write-up,
//! θ = (1 − ρ)(θ + ω·dt) + ρ·θ_acc for roll and pitch; yaw from the gyro alone.
//! Pure and deterministic. The whole filter state is in its output.

use ipc_types::*;
use quad_config::{AttitudeMode, StackConfig};

#[derive(Debug, Clone)]
pub struct Estimator {
    mode: AttitudeMode,
    rho: f64,
    out: AttitudeEst,
    last_tick: Option<u64>,
}

/// Roll and pitch of the gravity vector seen by the accelerometer (valid when not accelerating).
pub fn accel_angles(a: &[f64; 3]) -> [f64; 2] {
    let roll = a[1].atan2(a[2]);
    let pitch = (-a[0]).atan2((a[1] * a[1] + a[2] * a[2]).sqrt());
    [roll, pitch]
}

impl Estimator {
    pub fn new(cfg: &StackConfig) -> Estimator {
        let e = &cfg.gains.attitude_estimator;
        Estimator {
            mode: e.mode,
            rho: e.rho,
            out: AttitudeEst::default(),
            last_tick: None,
        }
    }

    /// A fresh instance that continues from the last published output (with its own ρ/mode).
    pub fn resume(cfg: &StackConfig, last: &AttitudeEst) -> Estimator {
        let mut e = Estimator::new(cfg);
        e.out = *last;
        e.last_tick = Some(last.header.tick);
        e
    }

    pub fn step(&mut self, imu: &ImuCal) -> AttitudeEst {
        let acc = accel_angles(&imu.accel);
        let dt = match self.last_tick {
            Some(t) if imu.header.tick > t => (imu.header.tick - t) as f64 * TICK_S,
            _ => TICK_S,
        };
        self.last_tick = Some(imu.header.tick);
        let o = &mut self.out;
        if imu.cal_state != cal_state::VALID {
            // standing still while calibrating: the accelerometer is the attitude
            o.euler = [acc[0], acc[1], 0.0];
            o.valid = 0;
        } else {
            o.valid = 1;
            let rho = match self.mode {
                AttitudeMode::GyroOnly => 0.0,
                AttitudeMode::Complementary => self.rho,
            };
            for i in 0..2 {
                o.euler[i] = (1.0 - rho) * (o.euler[i] + imu.gyro[i] * dt) + rho * acc[i];
            }
            o.euler[2] += imu.gyro[2] * dt;
        }
        o.header = imu.header;
        o.rates = imu.gyro;
        o.accel_angles = acc;
        o.rho = self.rho;
        o.mode = (self.mode == AttitudeMode::Complementary) as u64;
        *o
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn imu(tick: u64, gyro: [f64; 3], accel: [f64; 3]) -> ImuCal {
        ImuCal {
            header: Header::at(tick),
            gyro,
            accel,
            cal_state: cal_state::VALID,
            ..Default::default()
        }
    }

    fn cfg(mode: AttitudeMode, rho: f64) -> StackConfig {
        let mut c = StackConfig::defaults();
        c.gains.attitude_estimator.mode = mode;
        c.gains.attitude_estimator.rho = rho;
        c
    }

    #[test]
    fn gyro_only_integrates_rate() {
        let mut e = Estimator::new(&cfg(AttitudeMode::GyroOnly, 0.01));
        let mut o = AttitudeEst::default();
        for k in 0..500 {
            o = e.step(&imu(k, [0.1, -0.2, 0.3], [0.0, 0.0, 9.81]));
        }
        // 500 ticks of 2 ms at the rates: 0.1, −0.2, 0.3 rad (the first tick counts one dt)
        assert!((o.euler[0] - 0.1).abs() < 1e-9 && (o.euler[1] + 0.2).abs() < 1e-9);
        assert!((o.euler[2] - 0.3).abs() < 1e-9);
    }

    #[test]
    fn complementary_converges_to_accel_with_time_constant_dt_over_rho() {
        let rho = 0.01;
        let mut e = Estimator::new(&cfg(AttitudeMode::Complementary, rho));
        // tilted 10° in pitch, no rotation: the estimate approaches 10° as 1 − (1 − ρ)^n
        let th = 10f64.to_radians();
        let a = [-9.81 * th.sin(), 0.0, 9.81 * th.cos()];
        let n = 100;
        let mut o = AttitudeEst::default();
        for k in 0..n {
            o = e.step(&imu(k, [0.0; 3], a));
        }
        let expect = th * (1.0 - (1.0 - rho).powi(n as i32));
        assert!(
            (o.euler[1] - expect).abs() < 1e-12,
            "{} vs {}",
            o.euler[1],
            expect
        );
        assert!(o.euler[0].abs() < 1e-12);
        // a constant gyro bias gives a bounded steady-state error b·dt(1 − ρ)/ρ, not drift
        let b = 0.01;
        let mut e = Estimator::new(&cfg(AttitudeMode::Complementary, rho));
        for k in 0..5000 {
            o = e.step(&imu(k, [b, 0.0, 0.0], [0.0, 0.0, 9.81]));
        }
        let ss = b * TICK_S * (1.0 - rho) / rho;
        assert!((o.euler[0] - ss).abs() < 1e-9, "{} vs {ss}", o.euler[0]);
    }

    #[test]
    fn accel_angle_signs() {
        // positive pitch (nose down about +y) tilts thrust to +x: gravity appears on −x
        let th = 0.3f64;
        let p = accel_angles(&[-9.81 * th.sin(), 0.0, 9.81 * th.cos()]);
        assert!((p[1] - th).abs() < 1e-12);
        let ph = 0.2f64;
        let r = accel_angles(&[0.0, 9.81 * ph.sin(), 9.81 * ph.cos()]);
        assert!((r[0] - ph).abs() < 1e-12);
    }

    #[test]
    fn resume_is_seamless() {
        let c = cfg(AttitudeMode::Complementary, 0.01);
        let mut a = Estimator::new(&c);
        let mut last = AttitudeEst::default();
        for k in 0..100 {
            last = a.step(&imu(k, [0.1, 0.05, 0.0], [1.0, 0.5, 9.7]));
        }
        let mut b = Estimator::resume(&c, &last);
        for k in 100..200 {
            let x = a.step(&imu(k, [0.1, 0.05, 0.0], [1.0, 0.5, 9.7]));
            let y = b.step(&imu(k, [0.1, 0.05, 0.0], [1.0, 0.5, 9.7]));
            assert_eq!(x, y);
        }
    }
}
