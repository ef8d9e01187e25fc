//! Vehicle truth profiles (TOML). Only the plant reads these.

use crate::air::AirProfile;
use crate::battery::BatteryProfile;
use crate::faults::FaultsProfile;
use crate::floor::{Floor, FloorProfile};
use crate::spread::SpreadProfile;
use serde::{Deserialize, Serialize};
use std::path::Path;

#[derive(Debug, Clone, Deserialize, Serialize)]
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
    pub battery: BatteryProfile,
    /// Wind, turbulence and gusts (absent: still air).
    #[serde(default)]
    pub air: AirProfile,
    /// Unit-to-unit variation drawn per seed (absent: none).
    #[serde(default)]
    pub spread: SpreadProfile,
    /// Scheduled sensor faults (absent: none).
    #[serde(default)]
    pub faults: FaultsProfile,
}

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Body {
    pub mass: f64,
    pub inertia: [[f64; 3]; 3],
    pub arm_length: f64,
    pub yaw_torque_ratio: f64,
    pub collision_radius: f64,
    /// Centre-of-mass offset from the geometric centre, body axes, m.
    #[serde(default)]
    pub com_offset: [f64; 3],
}

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Motor {
    pub pwm_offset: f64,
    pub pwm_slope: f64,
    pub kappa: f64,
    pub tau_up: f64,
    pub tau_down: f64,
    pub high_throttle_thrust_loss: f64,
    pub speed_noise: f64,
    /// Propeller imbalance per rotor: amplitude of its tone at the rotor's own speed in the
    /// accelerometer (m/s²) and the gyro (rad/s), at `imu.hover_rotor_speed` (∝ Ω²).
    #[serde(default)]
    pub imbalance_accel: [f64; 4],
    #[serde(default)]
    pub imbalance_gyro: [f64; 4],
    /// Speed-dependent lag (drone-models' identified rotor model): dΩ/dt = (c − Ω)/τ +
    /// b·(c² − Ω²), `[b_up, b_down]` in 1/(rad/s · s), the direction's τ `tau_up`/`tau_down`
    /// (which may be `inf` where that direction's b > 0: a lag from the quadratic term alone).
    /// Absent or zero: the first-order lag of τ alone.
    #[serde(default)]
    pub lag_quadratic: [f64; 2],
    /// Rotor inertia about its spin axis, kg m²: the reaction torque of rotor acceleration and
    /// the gyroscopic torque of the rotors' angular momentum. Absent or 0: off.
    #[serde(default)]
    pub rotor_inertia: f64,
}

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Aero {
    pub drag: [f64; 3],
    pub rotor_radius: f64,
    pub ground_effect_coeff: f64,
    pub ground_effect_height: f64,
    pub ground_effect_max: f64,
    pub rotor_height: f64,
    /// Rotor drag at each hub from the hub's own air-relative velocity, the body's rotation
    /// included (rotorpy's H force, `−Ω_i·K·(v + ω × r_i)` at r_i, with its moment). Absent or
    /// false: one drag force at the centre of mass from the body's velocity alone.
    #[serde(default)]
    pub hub_drag: bool,
    /// Yaw torque from rotor speed, k·κ·Ω², as a rotor's drag torque is (true), or k·T from the
    /// thrust, which grows in ground effect and shrinks with the high-throttle loss (false,
    /// absent).
    #[serde(default)]
    pub yaw_torque_from_speed: bool,
}

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Room {
    pub size: [f64; 3],
    pub start: [f64; 3],
    pub start_yaw: f64,
}

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Contact {
    pub crash_speed: f64,
    pub tip_over_deg: f64,
    /// The vehicle stands on four feet, one under each rotor (absent: a rigid floor that holds
    /// it level until its thrust exceeds its weight, then lets it go at once).
    #[serde(default)]
    pub feet: Option<Feet>,
}

/// Four feet under the rotors, each a spring and damper against the floor with Coulomb
/// friction: a vehicle whose thrust is off centre (a centre-of-mass offset, a weaker motor)
/// pivots on the feet on one side before it lifts off, as a real one does, instead of being
/// released level with the whole torque at once.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Feet {
    /// How far the feet reach below the centre of mass, m.
    pub height: f64,
    /// Natural frequency of the vehicle bouncing on its four feet, Hz: each foot's stiffness is
    /// m·(2π·hz)²/4, whatever the vehicle's mass.
    pub hz: f64,
    /// Damping ratio of that bounce.
    pub damping: f64,
    /// Coulomb friction coefficient of a foot on the floor.
    pub friction: f64,
}

#[derive(Debug, Clone, Deserialize, Serialize)]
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
    /// Mounting misalignment (roll, pitch, yaw) on top of `rotation`, deg.
    #[serde(default)]
    pub misalignment_deg: [f64; 3],
    /// Scale factors per sensor axis.
    #[serde(default = "unit_scale")]
    pub gyro_scale: [f64; 3],
    #[serde(default = "unit_scale")]
    pub accel_scale: [f64; 3],
}

fn unit_scale() -> [f64; 3] {
    [1.0; 3]
}

/// How the range sensor's σ grows with distance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RangeSigma {
    /// `sigma_near` up to `near_m`, then linear to `sigma_far` at `max_m`.
    #[default]
    Linear,
    /// The Crazyflie's VL53L1x model (`mm_tof.c`): σ = sigma_near·(1 + e^{k(d − near_m)}),
    /// k such that σ(max_m) = sigma_far.
    Vl53l1x,
}

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct RangeSensor {
    pub sigma_near: f64,
    pub near_m: f64,
    pub sigma_far: f64,
    pub min_m: f64,
    pub max_m: f64,
    #[serde(default)]
    pub sigma_model: RangeSigma,
    /// Probability per sample of an outlier: a reading drawn from `outlier_m`, marked valid.
    #[serde(default)]
    pub outlier_rate: f64,
    #[serde(default = "range_outliers")]
    pub outlier_m: [f64; 2],
}

fn range_outliers() -> [f64; 2] {
    [5.0, 10.0]
}

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct FlowSensor {
    pub rad_per_count: f64,
    pub noise_counts: f64,
    pub min_height: f64,
    pub saturation: f64,
    /// Quality figure (SQUAL-like, 0..255) over the richest texture.
    #[serde(default = "squal_max")]
    pub squal_max: f64,
    /// Count noise σ = a + b·squal (the Crazyflie driver's adaptive fit, `flowdeck_v1v2.c`):
    /// [a, b]; absent: `noise_counts` whatever the quality.
    #[serde(default)]
    pub noise_fit: Option<[f64; 2]>,
    /// Below this quality the sensor tracks nothing: zero motion, quality 0.
    #[serde(default)]
    pub min_squal: f64,
    /// Probability per sample of a dropout (zero motion, quality 0).
    #[serde(default)]
    pub dropout_rate: f64,
    /// Probability per sample of an outlier of `outlier_counts` (either sign, one axis).
    #[serde(default)]
    pub outlier_rate: f64,
    #[serde(default = "flow_outliers")]
    pub outlier_counts: [f64; 2],
    /// The floor's texture (absent: uniformly rich).
    #[serde(default)]
    pub floor: Option<FloorProfile>,
    /// A new frame every this many samples of the flow topic, 1..=16 (1: every sample). A
    /// frame spans that many sample periods; the samples between frames report no motion
    /// (valid 0), as a sensor read faster than it images does.
    #[serde(default = "frame_every")]
    pub frame_every: u32,
}

fn frame_every() -> u32 {
    1
}
fn squal_max() -> f64 {
    150.0
}
fn flow_outliers() -> [f64; 2] {
    [100.0, 200.0]
}

#[derive(Debug, Clone, Deserialize, Serialize)]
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

    /// Names of the built-in profiles.
    pub const BUILT_IN: [&'static str; 5] = ["course", "mismatch", "indoor", "gusty", "writeup"];

    /// A profile by name (`course`, `mismatch`, `indoor`, `gusty`, `writeup`: built in; `family:N`: vehicle
    /// N of the family) or by path to a TOML file.
    pub fn named(v: &str) -> anyhow::Result<Profile> {
        // `family:N`: vehicle N of the Crazyflie-class family (plant/src/family.rs)
        if let Some(n) = crate::family::index_of(v) {
            return crate::family::profile(n?);
        }
        match v {
            "course" => parse_toml(COURSE, "plant/profiles/course.toml"),
            "mismatch" => parse_toml(MISMATCH, "plant/profiles/mismatch.toml"),
            "indoor" => parse_toml(INDOOR, "plant/profiles/indoor.toml"),
            "gusty" => parse_toml(GUSTY, "plant/profiles/gusty.toml"),
            "writeup" => parse_toml(WRITEUP, "plant/profiles/writeup.toml"),
            path => Profile::load(Path::new(path)),
        }
        .and_then(|p: Profile| {
            p.check()
                .map_err(|e| anyhow::anyhow!("plant/profiles/{v}.toml: {e}"))?;
            Ok(p)
        })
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
        let lq = self.motor.lag_quadratic;
        for (i, (k, tau)) in [
            ("motor.tau_up", self.motor.tau_up),
            ("motor.tau_down", self.motor.tau_down),
        ]
        .into_iter()
        .enumerate()
        {
            if !(lq[i].is_finite() && lq[i] >= 0.0) {
                return Err(format!(
                    "key `motor.lag_quadratic` must hold two numbers ≥ 0 (up, down), got {lq:?}"
                ));
            }
            let ok = tau > 0.0 && (tau.is_finite() || (tau == f64::INFINITY && lq[i] > 0.0));
            if !ok {
                return Err(format!(
                    "key `{k}` must be a positive number (or inf where `motor.lag_quadratic` \
                     of that direction is > 0), got {tau}"
                ));
            }
        }
        if !(self.motor.rotor_inertia.is_finite()
            && self.motor.rotor_inertia >= 0.0
            && self.motor.rotor_inertia < self.body.inertia[2][2])
        {
            return Err(format!(
                "key `motor.rotor_inertia` must be a number ≥ 0 kg m² below the body's yaw \
                 inertia, got {}",
                self.motor.rotor_inertia
            ));
        }
        if let Some(f) = &self.contact.feet {
            for (k, v, hi) in [
                ("contact.feet.height", f.height, 0.1),
                ("contact.feet.hz", f.hz, 200.0),
                ("contact.feet.damping", f.damping, 5.0),
                ("contact.feet.friction", f.friction, 5.0),
            ] {
                if !(v.is_finite() && v > 0.0 && v <= hi) {
                    return Err(format!("key `{k}` must be a number in (0, {hi}], got {v}"));
                }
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
        let nonneg = [
            ("motor.speed_noise", self.motor.speed_noise),
            ("imu.gyro_sigma_off", self.imu.gyro_sigma_off),
            ("imu.accel_sigma_off", self.imu.accel_sigma_off),
            ("imu.gyro_bias_sigma", self.imu.gyro_bias_sigma),
            ("imu.gyro_bias_walk", self.imu.gyro_bias_walk),
            ("range.sigma_near", self.range.sigma_near),
            ("range.sigma_far", self.range.sigma_far),
            ("range.min_m", self.range.min_m),
            ("flow.noise_counts", self.flow.noise_counts),
            ("flow.min_height", self.flow.min_height),
            ("flow.min_squal", self.flow.min_squal),
            ("rig.tacho_sigma", self.rig.tacho_sigma),
        ];
        for (k, v) in nonneg {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("key `{k}` must be a number ≥ 0, got {v}"));
            }
        }
        for (k, v) in [
            ("imu.gyro_sigma_hover", &self.imu.gyro_sigma_hover[..]),
            ("imu.accel_sigma_hover", &self.imu.accel_sigma_hover[..]),
            ("motor.imbalance_accel", &self.motor.imbalance_accel[..]),
            ("motor.imbalance_gyro", &self.motor.imbalance_gyro[..]),
        ] {
            if v.iter().any(|x| !(x.is_finite() && *x >= 0.0)) {
                return Err(format!("key `{k}` must hold numbers ≥ 0, got {v:?}"));
            }
        }
        for (k, v) in [
            ("range.outlier_rate", self.range.outlier_rate),
            ("flow.dropout_rate", self.flow.dropout_rate),
            ("flow.outlier_rate", self.flow.outlier_rate),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(format!(
                    "key `{k}` is a probability per sample: 0..1, got {v}"
                ));
            }
        }
        if !(1..=16).contains(&self.flow.frame_every) {
            return Err(format!(
                "key `flow.frame_every` is a count of samples: 1..=16, got {}",
                self.flow.frame_every
            ));
        }
        if !(self.flow.squal_max > 0.0 && self.flow.squal_max <= 255.0) {
            return Err(format!(
                "key `flow.squal_max` must lie in 0..255, got {}",
                self.flow.squal_max
            ));
        }
        if let Some([a, b]) = self.flow.noise_fit {
            if !(a.is_finite() && b.is_finite() && a + b * self.flow.squal_max > 0.0) {
                return Err(format!(
                    "key `flow.noise_fit` = [{a}, {b}] gives no positive σ at the best quality"
                ));
            }
        }
        if self.range.sigma_model == RangeSigma::Vl53l1x
            && !(self.range.sigma_far > self.range.sigma_near
                && self.range.max_m > self.range.near_m)
        {
            return Err(
                "keys `range.sigma_far`/`range.max_m`: the vl53l1x model needs sigma_far > \
                 sigma_near and max_m > near_m"
                    .into(),
            );
        }
        if !(self.range.outlier_m[0] >= self.range.max_m
            && self.range.outlier_m[1] >= self.range.outlier_m[0])
        {
            return Err(format!(
                "key `range.outlier_m` must be [min, max] with max_m ≤ min ≤ max, got {:?}",
                self.range.outlier_m
            ));
        }
        for (k, v) in [
            ("imu.gyro_scale", self.imu.gyro_scale),
            ("imu.accel_scale", self.imu.accel_scale),
        ] {
            if v.iter()
                .any(|s| !(s.is_finite() && (0.5..=1.5).contains(s)))
            {
                return Err(format!(
                    "key `{k}` must hold scale factors in 0.5..1.5, got {v:?}"
                ));
            }
        }
        if self
            .imu
            .misalignment_deg
            .iter()
            .any(|a| !(a.is_finite() && a.abs() <= 10.0))
        {
            return Err(format!(
                "key `imu.misalignment_deg` must hold angles within ±10°, got {:?}",
                self.imu.misalignment_deg
            ));
        }
        if self
            .body
            .com_offset
            .iter()
            .any(|c| !(c.is_finite() && c.abs() < self.body.arm_length))
        {
            return Err(format!(
                "key `body.com_offset` must lie within the arm length ({} m), got {:?}",
                self.body.arm_length, self.body.com_offset
            ));
        }
        if let Some(f) = &self.flow.floor {
            Floor::parse(f)?;
        }
        self.battery.check()?;
        self.air.check()?;
        self.spread.check()?;
        self.faults.check()?;
        Ok(())
    }

    /// Rotor speed commanded by a PWM value at the nominal supply voltage; 0 for PWM ≤ 0.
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
pub const INDOOR: &str = include_str!("../profiles/indoor.toml");
pub const GUSTY: &str = include_str!("../profiles/gusty.toml");
pub const WRITEUP: &str = include_str!("../profiles/writeup.toml");

impl Profile {
    /// Text of the built-in course profile.
    pub fn course_text() -> &'static str {
        COURSE
    }
}
