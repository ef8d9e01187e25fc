//! Vehicle truth profiles (TOML). Only the plant reads these.

use serde::Deserialize;
use std::path::Path;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Profile {
    pub body: Body,
    pub motor: Motor,
    pub aero: Aero,
    pub room: Room,
    pub contact: Contact,
    pub imu: Imu,
    pub range: RangeSensor,
    pub flow: FlowSensor,
    pub rig: Rig,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Body {
    pub mass: f64,
    pub inertia: [[f64; 3]; 3],
    pub arm_length: f64,
    pub yaw_torque_ratio: f64,
    pub collision_radius: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Motor {
    pub pwm_offset: f64,
    pub pwm_slope: f64,
    pub kappa: f64,
    pub tau_up: f64,
    pub tau_down: f64,
    pub high_throttle_thrust_loss: f64,
    pub speed_noise: f64,
    pub battery_full_v: f64,
    pub battery_empty_v: f64,
    pub battery_drain_s: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Aero {
    pub drag: [f64; 3],
    pub rotor_radius: f64,
    pub ground_effect_coeff: f64,
    pub ground_effect_height: f64,
    pub ground_effect_max: f64,
    pub rotor_height: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Room {
    pub size: [f64; 3],
    pub start: [f64; 3],
    pub start_yaw: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Contact {
    pub crash_speed: f64,
    pub tip_over_deg: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Imu {
    pub rotation: [[f64; 3]; 3],
    pub gyro_sigma_off: f64,
    pub gyro_sigma_hover: [f64; 3],
    pub vibration_tonal_share: f64,
    pub accel_sigma_off: f64,
    pub accel_sigma_hover: [f64; 3],
    pub hover_rotor_speed: f64,
    pub gyro_bias_sigma: f64,
    pub gyro_bias_walk: f64,
    pub gyro_bias_tau: f64,
    pub accel_bias: [f64; 3],
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RangeSensor {
    pub sigma_near: f64,
    pub near_m: f64,
    pub sigma_far: f64,
    pub min_m: f64,
    pub max_m: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlowSensor {
    pub rad_per_count: f64,
    pub noise_counts: f64,
    pub min_height: f64,
    pub saturation: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rig {
    pub pendulum_arm: f64,
    pub pendulum_damping: f64,
    pub tacho_sigma: f64,
}

/// Gravity of the plant's world, m/s².
pub const GRAVITY: f64 = 9.81;

pub use quad_config::{load_toml, parse_toml};

impl Profile {
    pub fn load(path: &Path) -> anyhow::Result<Profile> {
        let p: Profile = load_toml(path)?;
        p.check()
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        Ok(p)
    }

    /// A profile by name (`course`, `mismatch`: built in) or by path to a TOML file.
    pub fn named(v: &str) -> anyhow::Result<Profile> {
        match v {
            "course" => parse_toml(COURSE, "plant/profiles/course.toml"),
            "mismatch" => parse_toml(MISMATCH, "plant/profiles/mismatch.toml"),
            path => Profile::load(Path::new(path)),
        }
    }

    /// The built-in course profile (the same text as `plant/profiles/course.toml`).
    pub fn course() -> Profile {
        parse_toml(COURSE, "plant/profiles/course.toml").expect("built-in profile parses")
    }

    /// Physical sanity: positive masses, time constants and sizes.
    pub fn check(&self) -> Result<(), String> {
        let pos = [
            ("body.mass", self.body.mass),
            ("body.arm_length", self.body.arm_length),
            ("body.yaw_torque_ratio", self.body.yaw_torque_ratio),
            ("motor.pwm_slope", self.motor.pwm_slope),
            ("motor.kappa", self.motor.kappa),
            ("motor.tau_up", self.motor.tau_up),
            ("motor.tau_down", self.motor.tau_down),
            ("motor.battery_full_v", self.motor.battery_full_v),
            ("imu.hover_rotor_speed", self.imu.hover_rotor_speed),
            ("range.max_m", self.range.max_m),
            ("flow.rad_per_count", self.flow.rad_per_count),
            ("rig.pendulum_arm", self.rig.pendulum_arm),
        ];
        for (k, v) in pos {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("key `{k}` must be a positive number, got {v}"));
            }
        }
        for (i, s) in self.room.size.iter().enumerate() {
            if !(s.is_finite() && *s > 2.0 * self.body.collision_radius) {
                return Err(format!("key `room.size[{i}]` too small: {s}"));
            }
        }
        if self
            .imu
            .gyro_sigma_hover
            .iter()
            .any(|s| *s < self.imu.gyro_sigma_off)
        {
            return Err("key `imu.gyro_sigma_hover` must not be below gyro_sigma_off".into());
        }
        Ok(())
    }

    /// Rotor speed commanded by a PWM value (before battery sag); 0 for PWM ≤ 0.
    pub fn omega_from_pwm(&self, pwm: f64) -> f64 {
        if pwm <= 0.0 {
            0.0
        } else {
            ((pwm.min(255.0) - self.motor.pwm_offset) / self.motor.pwm_slope).max(0.0)
        }
    }
}

pub const COURSE: &str = include_str!("../profiles/course.toml");
pub const MISMATCH: &str = include_str!("../profiles/mismatch.toml");

impl Profile {
    /// Text of the built-in course profile.
    pub fn course_text() -> &'static str {
        COURSE
    }
}
