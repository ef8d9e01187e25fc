//! The battery: state of charge, open-circuit voltage, sag under load, and what the motors get.
//!
//! * The motor map of the profile (`motor.pwm_offset`, `motor.pwm_slope`) holds at the supply
//!   voltage `nominal_v` (the bench supply the vehicle was characterised on). A PWM duty d
//!   drives the motor with d·V_bat, so on a battery the rotor follows the map at the equivalent
//!   PWM d·V_bat/V_nominal: thrust per PWM falls with the voltage. This is what the Crazyflie
//!   firmware's battery compensation undoes (PWM scaled by V_motor / V_bat, `motors.c`).
//! * Electrical power per motor c·Ω³ (the aerodynamic power of a propeller), plus a constant
//!   draw of the electronics; the current I = P / V_bat drains the charge and sags the terminal
//!   voltage V_bat = OCV(SoC) − R·I.
//! * `capacity_mah = 0` is an ideal supply at `nominal_v`: no drain, no sag (the write-up's
//!   course chain, and every bench rig).

use serde::{Deserialize, Serialize};

/// The `[battery]` section of a truth profile.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BatteryProfile {
    /// Supply voltage at which the motor map holds, V.
    pub nominal_v: f64,
    /// Capacity, mAh; 0: an ideal supply at `nominal_v`.
    #[serde(default)]
    pub capacity_mah: f64,
    /// Internal resistance, Ω.
    #[serde(default)]
    pub internal_resistance: f64,
    /// Draw of the electronics with the motors off, A.
    #[serde(default)]
    pub idle_current: f64,
    /// Electrical power per motor = power_coeff·Ω³, W/(rad/s)³.
    #[serde(default)]
    pub power_coeff: f64,
    /// State of charge at power-up, 0..1.
    #[serde(default = "full")]
    pub initial_soc: f64,
    /// Open-circuit voltage by state of charge: [[soc, V], ...], soc rising from 0 to 1.
    #[serde(default)]
    pub ocv: Vec<[f64; 2]>,
    /// σ of the voltage the sensor reports, V.
    #[serde(default)]
    pub sensor_sigma_v: f64,
}

fn full() -> f64 {
    1.0
}

impl BatteryProfile {
    /// An ideal supply (no battery model).
    pub fn ideal(&self) -> bool {
        self.capacity_mah == 0.0
    }

    /// Physical sanity; errors name the key.
    pub fn check(&self) -> Result<(), String> {
        if !(self.nominal_v.is_finite() && self.nominal_v > 0.0) {
            return Err(format!(
                "key `battery.nominal_v` must be a positive number, got {}",
                self.nominal_v
            ));
        }
        for (k, v) in [
            ("battery.capacity_mah", self.capacity_mah),
            ("battery.internal_resistance", self.internal_resistance),
            ("battery.idle_current", self.idle_current),
            ("battery.power_coeff", self.power_coeff),
            ("battery.sensor_sigma_v", self.sensor_sigma_v),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("key `{k}` must be a number ≥ 0, got {v}"));
            }
        }
        if !(0.0..=1.0).contains(&self.initial_soc) {
            return Err(format!(
                "key `battery.initial_soc` must lie in 0..1, got {}",
                self.initial_soc
            ));
        }
        if !self.ideal() {
            if self.ocv.len() < 2 {
                return Err("key `battery.ocv` needs at least two [soc, V] points".into());
            }
            let ok = self
                .ocv
                .windows(2)
                .all(|w| w[1][0] > w[0][0] && w[1][1] >= w[0][1])
                && self.ocv.iter().all(|p| p[1] > 0.0 && p[0].is_finite())
                && self.ocv[0][0] <= 0.0
                && self.ocv[self.ocv.len() - 1][0] >= 1.0;
            if !ok {
                return Err(
                    "key `battery.ocv` must be [soc, V] points with soc rising from ≤ 0 to ≥ 1 \
                     and V positive and not falling"
                        .into(),
                );
            }
        }
        Ok(())
    }

    /// Open-circuit voltage at a state of charge (linear between the points, the end segments
    /// extended: a cell driven below its last point keeps falling).
    pub fn ocv_at(&self, soc: f64) -> f64 {
        if self.ideal() {
            return self.nominal_v;
        }
        let p = &self.ocv;
        let i = p
            .windows(2)
            .position(|w| soc <= w[1][0])
            .unwrap_or(p.len() - 2);
        let (a, b) = (p[i], p[i + 1]);
        (a[1] + (b[1] - a[1]) * (soc - a[0]) / (b[0] - a[0])).max(0.0)
    }
}

/// The battery's state.
#[derive(Debug, Clone)]
pub struct Battery {
    p: BatteryProfile,
    /// State of charge (may go below 0: a flat cell).
    soc: f64,
    /// Terminal voltage and current of the current tick.
    volts: f64,
    amps: f64,
}

impl Battery {
    pub fn new(p: &BatteryProfile) -> Battery {
        let mut b = Battery {
            p: p.clone(),
            soc: p.initial_soc,
            volts: p.nominal_v,
            amps: 0.0,
        };
        if !p.ideal() {
            b.volts = p.ocv_at(b.soc) - p.internal_resistance * p.idle_current;
            b.amps = p.idle_current;
        }
        b
    }

    /// Draws the current of rotor speeds `omega` for `dt` seconds; the terminal voltage that
    /// follows. An ideal supply stays at its nominal voltage.
    pub fn step(&mut self, omega: &[f64; 4], dt: f64) -> f64 {
        if self.p.ideal() {
            return self.volts;
        }
        let power: f64 = omega.iter().map(|o| self.p.power_coeff * o * o * o).sum();
        let ocv = self.p.ocv_at(self.soc);
        // the motors' I = P/V with V = OCV − R·(I + I_idle): the smaller root of
        // R·I² − (OCV − R·I_idle)·I + P = 0 (past the cell's peak power the voltage collapses)
        let r = self.p.internal_resistance;
        let ocv = ocv - r * self.p.idle_current;
        let motor_i = if r > 0.0 {
            let disc = ocv * ocv - 4.0 * r * power;
            if disc > 0.0 {
                (ocv - disc.sqrt()) / (2.0 * r)
            } else {
                ocv / (2.0 * r)
            }
        } else if ocv > 0.0 {
            power / ocv
        } else {
            0.0
        };
        let amps = motor_i + self.p.idle_current;
        self.amps = amps;
        self.volts = (ocv - r * motor_i).max(0.0);
        self.soc -= amps * dt / (self.p.capacity_mah * 3.6);
        self.volts
    }

    /// Terminal voltage, V.
    pub fn volts(&self) -> f64 {
        self.volts
    }
    /// Current drawn, A.
    pub fn amps(&self) -> f64 {
        self.amps
    }
    /// State of charge (below 0 once flat).
    pub fn soc(&self) -> f64 {
        self.soc
    }
    /// The equivalent PWM of the motor map for a commanded PWM: `pwm`·V_bat/V_nominal.
    pub fn equivalent_pwm(&self, pwm: f64) -> f64 {
        if self.p.ideal() {
            pwm
        } else {
            pwm * self.volts / self.p.nominal_v
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A Crazyflie-class 1S 250 mAh cell (the `indoor` profile's numbers).
    fn cell() -> BatteryProfile {
        BatteryProfile {
            nominal_v: 4.0,
            capacity_mah: 250.0,
            internal_resistance: 0.13,
            idle_current: 0.1,
            power_coeff: 6.5e-10,
            initial_soc: 1.0,
            ocv: vec![
                [0.0, 3.0],
                [0.05, 3.45],
                [0.1, 3.68],
                [0.5, 3.82],
                [0.9, 4.06],
                [1.0, 4.2],
            ],
            sensor_sigma_v: 0.0,
        }
    }

    #[test]
    fn sag_is_the_internal_resistance_times_the_current() {
        let p = cell();
        let mut b = Battery::new(&p);
        let idle = b.step(&[0.0; 4], 0.002);
        let ocv = p.ocv_at(b.soc());
        let loaded = b.step(&[1428.0; 4], 0.002);
        let i = b.amps();
        // P = 4·c·Ω³ at V = OCV − R·I
        assert!(
            (loaded - (ocv - 0.13 * i)).abs() < 1e-6,
            "{loaded} {ocv} {i}"
        );
        assert!(((idle - loaded) / (i - 0.1) - 0.13).abs() < 1e-3);
        let power = 4.0 * 6.5e-10 * 1428f64.powi(3);
        assert!(((i - 0.1) * loaded - power).abs() < 1e-6, "P = V·I");
        // hover current of a Crazyflie-class vehicle: ~2 A
        assert!((1.8..2.4).contains(&i), "{i} A");
    }

    #[test]
    fn charge_drains_with_the_current_and_the_voltage_follows_the_curve() {
        let p = cell();
        let mut b = Battery::new(&p);
        let dt = 0.002;
        let mut t = 0.0;
        let (mut v_half, mut i_half) = (0.0, 0.0);
        while b.soc() > 0.0 {
            b.step(&[1428.0; 4], dt);
            t += dt;
            if v_half == 0.0 && b.soc() <= 0.5 {
                (v_half, i_half) = (b.volts(), b.amps());
            }
        }
        // 250 mAh at ~2.1 A: ~7 min, the Crazyflie's published flight time
        assert!((380.0..480.0).contains(&t), "{t} s");
        assert!((v_half - (3.82 - 0.13 * i_half)).abs() < 0.01, "{v_half}");
        // flat: the voltage keeps falling below the curve's last point
        for _ in 0..5000 {
            b.step(&[1428.0; 4], dt);
        }
        assert!(b.volts() < 2.9, "{}", b.volts());
    }

    #[test]
    fn thrust_per_pwm_falls_with_the_voltage() {
        let mut b = Battery::new(&cell());
        b.step(&[1428.0; 4], 0.002);
        let v = b.volts();
        assert!((b.equivalent_pwm(200.0) - 200.0 * v / 4.0).abs() < 1e-12);
        let ideal = BatteryProfile {
            capacity_mah: 0.0,
            ..cell()
        };
        let mut s = Battery::new(&ideal);
        assert_eq!(s.step(&[2000.0; 4], 0.002), 4.0);
        assert_eq!(s.equivalent_pwm(137.5), 137.5);
    }

    #[test]
    fn bad_battery_values_are_refused_naming_the_key() {
        let mut p = cell();
        p.internal_resistance = -0.1;
        assert!(p
            .check()
            .unwrap_err()
            .contains("battery.internal_resistance"));
        let mut p = cell();
        p.ocv = vec![[0.0, 3.0], [0.5, 2.9], [1.0, 4.2]];
        assert!(p.check().unwrap_err().contains("battery.ocv"));
        cell().check().unwrap();
    }
}
