//! The imperfections of one vehicle: what makes it differ from its drawing. Fixed offsets come
//! from the profile's `[body]`, `[motor]` and `[imu]` keys; the unit-to-unit spread of the
//! `[spread]` section is drawn once per seed (each seed is another vehicle off the same line).
//!
//! Nothing here is published for the Crazyflie: the profiles' spreads are sampled values, as
//! their comments say.

use crate::profile::Profile;
use nalgebra::{Matrix3, Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

/// The `[spread]` section: σ of each unit-to-unit variation. Absent: none.
#[derive(Debug, Clone, Default, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SpreadProfile {
    /// Relative σ of κ per motor.
    #[serde(default)]
    pub kappa_sigma: f64,
    /// Relative σ of the motor lag τ per motor.
    #[serde(default)]
    pub tau_sigma: f64,
    /// σ of the centre-of-mass offset per horizontal axis, mm.
    #[serde(default)]
    pub com_sigma_mm: f64,
    /// σ of the IMU's mounting misalignment per axis, deg.
    #[serde(default)]
    pub imu_misalignment_sigma_deg: f64,
    /// σ of the IMU's scale factors (gyro and accelerometer, per axis), relative.
    #[serde(default)]
    pub imu_scale_sigma: f64,
}

impl SpreadProfile {
    pub fn check(&self) -> Result<(), String> {
        for (k, v) in [
            ("spread.kappa_sigma", self.kappa_sigma),
            ("spread.tau_sigma", self.tau_sigma),
            ("spread.com_sigma_mm", self.com_sigma_mm),
            (
                "spread.imu_misalignment_sigma_deg",
                self.imu_misalignment_sigma_deg,
            ),
            ("spread.imu_scale_sigma", self.imu_scale_sigma),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("key `{k}` must be a number ≥ 0, got {v}"));
            }
        }
        for (k, v) in [
            ("spread.kappa_sigma", self.kappa_sigma),
            ("spread.tau_sigma", self.tau_sigma),
            ("spread.imu_scale_sigma", self.imu_scale_sigma),
        ] {
            if v > 0.2 {
                return Err(format!(
                    "key `{k}` = {v}: a relative spread above 0.2 is not one vehicle type"
                ));
            }
        }
        Ok(())
    }
}

/// One vehicle's imperfections, as drawn.
#[derive(Debug, Clone, PartialEq)]
pub struct Imperfections {
    /// κ per motor, N/(rad/s)².
    pub kappa: [f64; 4],
    /// Motor lag (up, down) per motor, s.
    pub tau: [[f64; 2]; 4],
    /// Quadratic lag coefficient (up, down) per motor, 1/(rad/s · s) (`motor.lag_quadratic`;
    /// the spread that slows τ by f divides it by f).
    pub lag_quadratic: [[f64; 2]; 4],
    /// Centre-of-mass offset from the geometric centre (body axes), m.
    pub com: Vector3<f64>,
    /// Sensor axes = gyro_map · body axes (mounting rotation, misalignment, then scale).
    pub gyro_map: Matrix3<f64>,
    pub accel_map: Matrix3<f64>,
    /// Propeller imbalance tones per rotor at hover speed: accelerometer (m/s²), gyro (rad/s).
    pub imbalance_accel: [f64; 4],
    pub imbalance_gyro: [f64; 4],
}

impl Imperfections {
    /// The ideal vehicle of the profile: no offset, no spread, the IMU at its nominal mounting.
    pub fn ideal(p: &Profile) -> Imperfections {
        let r = crate::sim::m3(p.imu.rotation);
        Imperfections {
            kappa: [p.motor.kappa; 4],
            tau: [[p.motor.tau_up, p.motor.tau_down]; 4],
            lag_quadratic: [p.motor.lag_quadratic; 4],
            com: Vector3::zeros(),
            gyro_map: r,
            accel_map: r,
            imbalance_accel: [0.0; 4],
            imbalance_gyro: [0.0; 4],
        }
    }

    /// The vehicle of seed `seed`: the profile's fixed imperfections plus its spread, drawn on a
    /// random stream of its own.
    pub fn draw(p: &Profile, seed: u64) -> Imperfections {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(crate::streams::SPREAD);
        let mut n = || rng.sample::<f64, _>(StandardNormal);
        let s = &p.spread;
        let m = &p.motor;
        // draw every variate in a fixed order, whatever the σ (a zero σ draws too: the other
        // imperfections of a seed stay the same when one spread is turned off)
        let dk: [f64; 4] = std::array::from_fn(|_| n());
        let dt: [f64; 4] = std::array::from_fn(|_| n());
        let dc = [n(), n()];
        let dm = [n(), n(), n()];
        let dsg = [n(), n(), n()];
        let dsa = [n(), n(), n()];
        let com = Vector3::new(
            p.body.com_offset[0] + dc[0] * s.com_sigma_mm * 1e-3,
            p.body.com_offset[1] + dc[1] * s.com_sigma_mm * 1e-3,
            p.body.com_offset[2],
        );
        let mis = p.imu.misalignment_deg;
        let sig = s.imu_misalignment_sigma_deg;
        let angles: [f64; 3] = std::array::from_fn(|i| (mis[i] + dm[i] * sig).to_radians());
        let r_mis = Rotation3::from_euler_angles(angles[0], angles[1], angles[2]).into_inner();
        let mount = crate::sim::m3(p.imu.rotation);
        let scale = |base: [f64; 3], d: [f64; 3]| {
            Matrix3::from_diagonal(&Vector3::from_fn(|i, _| {
                base[i] * (1.0 + d[i] * s.imu_scale_sigma)
            }))
        };
        Imperfections {
            kappa: std::array::from_fn(|i| m.kappa * (1.0 + dk[i] * s.kappa_sigma)),
            tau: std::array::from_fn(|i| {
                let f = (1.0 + dt[i] * s.tau_sigma).max(0.2);
                [m.tau_up * f, m.tau_down * f]
            }),
            lag_quadratic: std::array::from_fn(|i| {
                let f = (1.0 + dt[i] * s.tau_sigma).max(0.2);
                m.lag_quadratic.map(|b| b / f)
            }),
            com,
            gyro_map: scale(p.imu.gyro_scale, dsg) * r_mis * mount,
            accel_map: scale(p.imu.accel_scale, dsa) * r_mis * mount,
            imbalance_accel: m.imbalance_accel,
            imbalance_gyro: m.imbalance_gyro,
        }
    }

    /// Torque of the thrust about the centre of mass from its offset, per newton of total
    /// thrust (body axes): the rotors sit at −com from it, thrust along body z.
    pub fn com_torque_per_newton(&self) -> Vector3<f64> {
        Vector3::new(-self.com.y, self.com.x, 0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spread_profile() -> Profile {
        let mut p = Profile::course();
        p.spread = SpreadProfile {
            kappa_sigma: 0.03,
            tau_sigma: 0.15,
            com_sigma_mm: 3.0,
            imu_misalignment_sigma_deg: 0.5,
            imu_scale_sigma: 0.01,
        };
        p
    }

    #[test]
    fn spreads_have_the_profiles_sigma_over_many_vehicles() {
        let p = spread_profile();
        let n = 4000;
        let (mut k2, mut t2, mut c2, mut g2) = (0.0, 0.0, 0.0, 0.0);
        for seed in 0..n {
            let v = Imperfections::draw(&p, seed);
            k2 += (v.kappa[1] / p.motor.kappa - 1.0).powi(2);
            t2 += (v.tau[2][0] / p.motor.tau_up - 1.0).powi(2);
            c2 += (v.com.x * 1e3).powi(2);
            g2 += (v.gyro_map[(1, 1)] - 1.0).powi(2);
        }
        let s = |x: f64| (x / n as f64).sqrt();
        assert!((s(k2) / 0.03 - 1.0).abs() < 0.06, "κ {}", s(k2));
        assert!((s(t2) / 0.15 - 1.0).abs() < 0.06, "τ {}", s(t2));
        assert!((s(c2) / 3.0 - 1.0).abs() < 0.06, "com {}", s(c2));
        // the diagonal of a small rotation is ~1: the scale factor dominates its spread
        assert!((s(g2) / 0.01 - 1.0).abs() < 0.1, "scale {}", s(g2));
    }

    #[test]
    fn the_same_seed_draws_the_same_vehicle_and_no_spread_is_the_ideal_one() {
        let p = spread_profile();
        assert_eq!(Imperfections::draw(&p, 5), Imperfections::draw(&p, 5));
        assert_ne!(Imperfections::draw(&p, 5), Imperfections::draw(&p, 6));
        let c = Profile::course();
        assert_eq!(Imperfections::draw(&c, 5), Imperfections::ideal(&c));
    }

    #[test]
    fn com_offset_torque_is_weight_times_lever() {
        let mut p = Profile::course();
        p.body.com_offset = [0.002, -0.003, 0.0];
        let v = Imperfections::draw(&p, 1);
        let t = v.com_torque_per_newton() * 0.314;
        // the CoM 3 mm to the right (−y): the thrust pushes the left side up, a positive roll
        assert!((t.x - 0.003 * 0.314).abs() < 1e-15 && (t.y - 0.002 * 0.314).abs() < 1e-15);
    }
}
