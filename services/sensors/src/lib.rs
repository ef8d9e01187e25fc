//! Sensor frontend: raw IMU (sensor units, sensor axes) → calibrated IMU (SI, body axes), with
//! gyro-bias calibration from a still window. Pure and deterministic.
//!
//! The still test restarts the window whenever the vehicle moves: any sample with |ω| above
//! `max_gyro_abs`, an accelerometer magnitude off gravity by more than `accel_tolerance`, a change
//! of magnitude above `max_accel_change`, or a window whose per-axis gyro variance exceeds
//! `max_gyro_var`. The stack does not arm until the bias is valid.

use ipc_types::*;
use quad_config::{Calibration, StackConfig};

#[derive(Debug, Clone)]
pub struct Frontend {
    cal: Calibration,
    /// body = rot_t · sensor
    rot_t: [[f64; 3]; 3],
    gravity: f64,
    state: ImuCal,
}

impl Frontend {
    pub fn new(cfg: &StackConfig) -> Frontend {
        let r = cfg.vehicle.imu_rotation;
        let rot_t = std::array::from_fn(|i| std::array::from_fn(|j| r[j][i]));
        let mut state = ImuCal::default();
        state.win_acc_min = f64::INFINITY;
        state.win_acc_max = f64::NEG_INFINITY;
        Frontend {
            cal: cfg.gains.calibration.clone(),
            rot_t,
            gravity: cfg.vehicle.gravity,
            state,
        }
    }

    /// A fresh instance that continues from the last published output.
    pub fn resume(cfg: &StackConfig, last: &ImuCal) -> Frontend {
        let mut f = Frontend::new(cfg);
        f.state = *last;
        f
    }

    pub fn state(&self) -> &ImuCal {
        &self.state
    }

    fn to_body(&self, v: [f64; 3]) -> [f64; 3] {
        std::array::from_fn(|i| (0..3).map(|j| self.rot_t[i][j] * v[j]).sum())
    }

    fn restart_window(&mut self) {
        let s = &mut self.state;
        s.win_sum = [0.0; 3];
        s.win_sumsq = [0.0; 3];
        s.win_count = 0;
        s.win_acc_min = f64::INFINITY;
        s.win_acc_max = f64::NEG_INFINITY;
        s.restarts += 1;
    }

    pub fn step(&mut self, raw: &RawImu) -> ImuCal {
        let gyro_raw = self.to_body(raw.gyro_dps.map(f64::to_radians));
        let accel = self.to_body(raw.accel_g.map(|a| a * G0));
        if self.state.cal_state == cal_state::COLLECTING {
            self.collect(&gyro_raw, &accel);
        }
        let s = &mut self.state;
        s.header = raw.header;
        s.gyro = std::array::from_fn(|i| gyro_raw[i] - s.gyro_bias[i]);
        s.accel = accel;
        *s
    }

    fn collect(&mut self, gyro: &[f64; 3], accel: &[f64; 3]) {
        let c = &self.cal;
        let mag = accel.iter().map(|a| a * a).sum::<f64>().sqrt();
        let moving = gyro.iter().any(|w| w.abs() > c.max_gyro_abs)
            || (mag - self.gravity).abs() > c.accel_tolerance
            || (self.state.win_count > 0
                && (mag.max(self.state.win_acc_max) - mag.min(self.state.win_acc_min))
                    > c.max_accel_change);
        if moving {
            self.restart_window();
            return;
        }
        let s = &mut self.state;
        for i in 0..3 {
            s.win_sum[i] += gyro[i];
            s.win_sumsq[i] += gyro[i] * gyro[i];
        }
        s.win_acc_min = s.win_acc_min.min(mag);
        s.win_acc_max = s.win_acc_max.max(mag);
        s.win_count += 1;
        if s.win_count >= c.window {
            let n = s.win_count as f64;
            let mean: [f64; 3] = std::array::from_fn(|i| s.win_sum[i] / n);
            let var_ok = (0..3).all(|i| s.win_sumsq[i] / n - mean[i] * mean[i] <= c.max_gyro_var);
            if var_ok {
                s.gyro_bias = mean;
                s.cal_state = cal_state::VALID;
            } else {
                self.restart_window();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn raw(tick: u64, gyro_rad: [f64; 3], accel: [f64; 3]) -> RawImu {
        RawImu {
            header: Header::at(tick),
            gyro_dps: gyro_rad.map(f64::to_degrees),
            accel_g: accel.map(|a| a / G0),
        }
    }

    #[test]
    fn still_vehicle_calibrates_bias_and_units() {
        let cfg = StackConfig::defaults();
        let mut f = Frontend::new(&cfg);
        let bias = [0.02, -0.01, 0.03];
        let mut out = ImuCal::default();
        for k in 0..cfg.gains.calibration.window {
            out = f.step(&raw(k, bias, [0.0, 0.0, 9.8196]));
        }
        assert_eq!(out.cal_state, cal_state::VALID);
        for i in 0..3 {
            assert!((out.gyro_bias[i] - bias[i]).abs() < 1e-12);
        }
        let o = f.step(&raw(
            600,
            [bias[0] + 0.5, bias[1], bias[2]],
            [0.0, 0.0, 9.8],
        ));
        assert!((o.gyro[0] - 0.5).abs() < 1e-12 && o.gyro[1].abs() < 1e-12);
        assert!((o.accel[2] - 9.8).abs() < 1e-12);
    }

    #[test]
    fn moving_vehicle_is_refused() {
        let cfg = StackConfig::defaults();
        let mut f = Frontend::new(&cfg);
        // a slow rotation (0.5 rad/s) keeps restarting the window: never valid
        for k in 0..3000 {
            let o = f.step(&raw(k, [0.5, 0.0, 0.0], [0.0, 0.0, 9.81]));
            assert_eq!(o.cal_state, cal_state::COLLECTING);
        }
        // a shaken accelerometer (magnitude swings) is refused too
        let mut f = Frontend::new(&cfg);
        for k in 0..3000 {
            let a = if k % 100 < 50 { 9.81 } else { 10.8 };
            let o = f.step(&raw(k, [0.0; 3], [0.0, 0.0, a]));
            assert_eq!(o.cal_state, cal_state::COLLECTING);
        }
        assert!(f.state().restarts > 10);
        // vibration-level gyro noise (motors on) fails the variance test
        let mut f = Frontend::new(&cfg);
        for k in 0..3000u64 {
            let w = if k % 2 == 0 { 0.03 } else { -0.03 };
            let o = f.step(&raw(k, [w, 0.0, 0.0], [0.0, 0.0, 9.81]));
            assert_eq!(o.cal_state, cal_state::COLLECTING);
        }
    }

    #[test]
    fn resume_continues_from_last_output() {
        let cfg = StackConfig::defaults();
        let mut a = Frontend::new(&cfg);
        let mut last = ImuCal::default();
        for k in 0..300 {
            last = a.step(&raw(k, [0.01, 0.0, 0.0], [0.0, 0.0, 9.81]));
        }
        let mut b = Frontend::resume(&cfg, &last);
        for k in 300..600 {
            let x = a.step(&raw(k, [0.01, 0.0, 0.0], [0.0, 0.0, 9.81]));
            let y = b.step(&raw(k, [0.01, 0.0, 0.0], [0.0, 0.0, 9.81]));
            assert_eq!(x, y);
        }
        assert_eq!(b.state().cal_state, cal_state::VALID);
    }

    #[test]
    fn rotated_mounting_maps_to_body_axes() {
        let mut cfg = StackConfig::defaults();
        // sensor x = body y, sensor y = −body x
        cfg.vehicle.imu_rotation = [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]];
        let mut f = Frontend::new(&cfg);
        let o = f.step(&raw(0, [0.0, -0.2, 0.0], [0.0, 0.0, 9.81]));
        assert!((o.gyro[0] - 0.2).abs() < 1e-12, "{:?}", o.gyro);
    }
}
