//! The stack's configuration: the vehicle as identified by our characterization tools
//! (`config/vehicle.toml`) and the gains and mission (`config/gains.toml`).
//!
//! The stack never reads the plant's truth profile. Every key is required; a missing, unknown or
//! malformed key is an error that names the file and the key.

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

mod cascade;
mod commander;
mod mavlink;
pub use cascade::{cascade_margins, cascade_scale};
pub use commander::*;
pub use mavlink::*;

/// Loads a TOML file into `T`; errors name the file, the line and the offending key.
pub fn load_toml<T: serde::de::DeserializeOwned>(path: &Path) -> anyhow::Result<T> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| anyhow::anyhow!("cannot read {}: {e}", path.display()))?;
    parse_toml(&text, &path.display().to_string())
}

/// Parses TOML text; `origin` names the source in errors.
pub fn parse_toml<T: serde::de::DeserializeOwned>(text: &str, origin: &str) -> anyhow::Result<T> {
    toml::from_str(text).map_err(|e| {
        let loc = e
            .span()
            .map(|s| {
                let start = s.start.min(text.len());
                let line = text[..start].lines().count().max(1);
                // a value error (wrong type, bad number) names the line only: add its key
                // (an unknown-field error names it already)
                match key_at(text, start) {
                    Some(k) if !e.message().contains(&format!("`{}`", leaf(&k))) => {
                        format!(" (line {line}, key `{k}`)")
                    }
                    _ => format!(" (line {line})"),
                }
            })
            .unwrap_or_default();
        anyhow::anyhow!("{origin}{loc}: {}", e.message())
    })
}

/// The dotted key (`table.key`) of the `key = value` line holding byte `at` of `text`.
/// The last part of a dotted key.
fn leaf(key: &str) -> &str {
    key.rsplit('.').next().unwrap_or(key)
}

fn key_at(text: &str, at: usize) -> Option<String> {
    let begin = text[..at].rfind('\n').map_or(0, |i| i + 1);
    let end = text[at..].find('\n').map_or(text.len(), |i| at + i);
    let (key, _) = text[begin..end].split_once('=')?;
    let key = key.trim();
    if key.is_empty() || key.starts_with('#') || key.starts_with('[') {
        return None;
    }
    let table = text[..begin].lines().rev().map(str::trim).find_map(|l| {
        l.strip_prefix('[')
            .and_then(|l| l.split(']').next())
            .map(|t| t.trim().trim_matches('[').to_string())
    });
    Some(match table {
        Some(t) if !t.is_empty() => format!("{t}.{key}"),
        _ => key.to_string(),
    })
}

/// The vehicle as identified (mass from a scale, geometry from a ruler, the rest from our
/// characterization experiments).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Vehicle {
    pub mass: f64,
    /// Inertia diagonal, kg m².
    pub inertia: [f64; 3],
    pub arm_length: f64,
    pub yaw_torque_ratio: f64,
    /// PWM = pwm_offset + pwm_slope · Ω.
    pub pwm_offset: f64,
    pub pwm_slope: f64,
    /// T = kappa · Ω² (the fit through the origin over the hover range).
    pub kappa: f64,
    /// The measured thrust relative to kappa·Ω² at rotor speeds Ω: [[Ω rad/s, factor], ...],
    /// Ω rising (linear in between, flat beyond the ends; empty: 1 everywhere). It carries a
    /// propeller's loss of thrust at high throttle into the mixer.
    pub thrust_factor: Vec<[f64; 2]>,
    pub gravity: f64,
    /// Sensor axes = imu_rotation · body axes.
    pub imu_rotation: [[f64; 3]; 3],
    /// First-order motor lag spinning up and down, s (step responses on the motor stand).
    pub motor_tau_up: f64,
    pub motor_tau_down: f64,
    /// Supply voltage at which the PWM map holds (the stand's supply as its sensor read it), V.
    pub battery_ref_v: f64,
    /// Where these numbers came from (tool, date, data).
    pub provenance: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    /// Samples in the still window for the gyro bias.
    pub window: u64,
    /// Largest per-axis gyro variance of a still window, (rad/s)².
    pub max_gyro_var: f64,
    /// Largest |ω| of any sample while still, rad/s (turn-on bias included).
    pub max_gyro_abs: f64,
    /// Accelerometer magnitude must stay within this of gravity, m/s².
    pub accel_tolerance: f64,
    /// Largest change of accelerometer magnitude within the window, m/s².
    pub max_accel_change: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AttitudeMode {
    GyroOnly,
    Complementary,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AttitudeEstimator {
    pub mode: AttitudeMode,
    /// Complementary filter weight ρ of the accelerometer angle per 500 Hz tick.
    pub rho: f64,
}

/// Which rotation rate is subtracted from the optical flow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum FlowRotation {
    /// The calibrated gyro (the write-up's formula).
    #[default]
    Gyro,
    /// The rate of the attitude estimate (gyro plus the complementary filter's correction):
    /// unbiased in steady hover, but wrong in accelerated flight.
    Attitude,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeightFlow {
    /// Weight of a new range measurement in height and vertical velocity (write-up: 0.3).
    pub height_mix: f64,
    /// Weight of a new flow measurement in the horizontal velocity, v = (1 − mix)·v +
    /// mix·v_meas: the form of `height_mix` and of the write-up's framework (its handout: 0.1;
    /// the write-up's tuning: 0.7).
    pub flow_mix: f64,
    /// Range and flow samples older than this are rejected, s.
    pub max_age_s: f64,
    pub range_min: f64,
    pub range_max: f64,
    /// Flow is not trusted below this height, m.
    pub flow_min_height: f64,
    pub flow_saturation: f64,
    /// Samples taken with cos φ cos θ below this are rejected.
    pub min_tilt_cos: f64,
    /// Optical flow sign and gyro compensation on (off only for the write-up's comparison).
    pub gyro_compensation: bool,
    /// The rotation rate used for the compensation (`gyro` or `attitude`).
    #[serde(default)]
    pub flow_rotation: FlowRotation,
    /// Tilt correction h = d cos φ cos θ on (off only for the write-up's comparison).
    pub tilt_correction: bool,
    /// Flow samples below this quality (SQUAL-like figure) are rejected.
    pub min_squal: f64,
    /// Flow samples with |counts| at or above this on an axis are outliers (the Crazyflie
    /// driver's rule).
    pub flow_outlier_counts: f64,
    /// Range measurements further than this from the predicted height are rejected, m ...
    pub range_gate_m: f64,
    /// ... unless this many in a row are: then the floor really moved (a step), and the next
    /// one is taken.
    pub range_gate_reacquire: u64,
    /// With no flow for longer than `max_age_s` the horizontal velocity decays with this time
    /// constant (dead reckoning on a fading velocity), s.
    pub flow_loss_decay_s: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AttitudeControl {
    /// Rate-loop time constants roll, pitch, yaw, s.
    pub tau_rate: [f64; 3],
    /// Angle-loop time constants roll, pitch, yaw, s.
    pub tau_angle: [f64; 3],
    /// Largest commanded tilt, deg.
    pub max_tilt_deg: f64,
    /// Time constant of the rate loop's torque trim per axis, s (0: off): it integrates the
    /// difference between the angular acceleration measured and the one the motors were
    /// commanded (through their lag), i.e. the torque nobody commanded, such as a
    /// centre-of-mass offset's, and cancels it. A commanded manoeuvre does not wind it up.
    pub torque_trim_s: [f64; 3],
    /// Authority of the torque trim: the largest torque it may cancel, as a fraction of the
    /// weight times the lever (arm length for roll and pitch, yaw torque ratio for yaw).
    pub torque_trim_fraction: f64,
    /// Phase margin the cascade keeps on this vehicle, deg (0: fly the time constants as
    /// configured): that of the angle loop ω_des = (θ_des − θ)/τ_angle, closed through the rate
    /// loop α = (ω_des − ω)/τ_rate, the motors' lag (`vehicle.motor_tau_*`) and `loop_delay_s`
    /// onto the body's inertia ([`cascade_margins`]). An axis whose configured time constants
    /// leave less flies them all (rate, angle, torque trim) the smallest common factor slower
    /// that keeps it ([`cascade_scale`]).
    pub phase_margin_deg: f64,
    /// The loop's delay besides the motor lag (sampling, estimation, the mixer), s.
    pub loop_delay_s: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HoverControl {
    /// Horizontal velocity time constant τh: a = −v/τh, s.
    pub tau_velocity: f64,
    /// Weak position hold on the dead-reckoned position.
    pub position_hold: bool,
    /// Position time constant: a += −(p − p_des)/(τh·τp), s.
    pub tau_position: f64,
    /// Altitude loop natural frequency ωn (rad/s) and damping ζ.
    pub height_omega_n: f64,
    pub height_zeta: f64,
    /// Integral of the height error into a thrust trim (1/s³; 0 = off, as in the write-up).
    pub height_ki: f64,
    /// Authority of the thrust trim: the weight error it may absorb, as a fraction of the
    /// weight (bounded by half the thrust headroom the vehicle's map leaves).
    pub trim_authority: f64,
    /// Flow older than this: hold the trimmed attitude level instead of damping velocity, s.
    pub flow_hold_s: f64,
    /// Flow lost for this long in the hover: land, s.
    pub flow_land_s: f64,
    /// Largest commanded vertical acceleration magnitude, m/s².
    pub max_accel_z: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Mission {
    pub takeoff_height: f64,
    pub spin_up_s: f64,
    pub takeoff_s: f64,
    /// Hover time before landing, s.
    pub hover_s: f64,
    pub land_speed: f64,
    /// Scripted attitude steps (experiments): (time after hover start s, roll deg, pitch deg).
    pub attitude_steps: Vec<[f64; 3]>,
    /// Duration of each scripted attitude step, s.
    pub step_hold_s: f64,
    /// `mission`: take off after the calibration and fly this mission; `commanded`: wait on
    /// the ground for commands.
    pub start: MissionStart,
    /// Waypoints flown after the take-off, in order, instead of the hover: [x, y, height m,
    /// yaw deg, hold s] in the start point's frame (`flightctl run --mission FILE`); then land.
    pub waypoints: Vec<[f64; 5]>,
}

/// How a run's commander starts ([`Mission::start`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MissionStart {
    Mission,
    Commanded,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Mixer {
    /// PWM of an armed motor at idle.
    pub pwm_idle: f64,
    /// Failsafe: hold the last command for this long, s.
    pub hold_s: f64,
    /// then level out and descend until this age, s; then stop the motors.
    pub descend_s: f64,
    /// Thrust fraction of the weight while descending blind.
    pub descend_thrust: f64,
    /// The rotor-speed response the mixer makes of slower motors, s (0: the motors' own lag):
    /// it commands each rotor through the inverse of its identified lag
    /// (`vehicle.motor_tau_up`/`_down`), so that the rotor reaches a new speed target with
    /// this time constant instead, as far as the motors' range allows.
    pub lag_target_s: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BatteryGains {
    /// Weight of a new voltage sample in the filtered voltage (per 100 Hz sample).
    pub filter: f64,
    /// The mixer scales PWM by the reference voltage over the filtered battery voltage.
    pub compensation: bool,
    /// Below this filtered voltage for `land_after_s` the vehicle lands, V.
    pub land_v: f64,
    pub land_after_s: f64,
}

/// Gains, estimator weights and mission (`config/gains.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Gains {
    pub calibration: Calibration,
    pub attitude_estimator: AttitudeEstimator,
    pub height_flow: HeightFlow,
    pub attitude_control: AttitudeControl,
    pub hover: HoverControl,
    pub mission: Mission,
    pub mixer: Mixer,
    pub battery: BatteryGains,
    pub commander: Commander,
    pub mavlink: MavlinkLink,
}

/// The most waypoints a mission holds (the commander keeps them in its setpoint:
/// `ipc_types::MAX_WAYPOINTS`, checked equal by the controller's tests).
pub const MAX_MISSION_WAYPOINTS: usize = 16;

/// Everything the stack flies on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StackConfig {
    pub vehicle: Vehicle,
    pub gains: Gains,
}

impl StackConfig {
    pub fn load(vehicle: &Path, gains: &Path) -> anyhow::Result<StackConfig> {
        let cfg = StackConfig {
            vehicle: load_toml(vehicle)?,
            gains: load_toml(gains)?,
        };
        // a value that parses but makes no sense: name the file it came from too
        cfg.check().map_err(|e| {
            let file = if e.to_string().contains("`vehicle.") {
                vehicle
            } else {
                gains
            };
            anyhow::anyhow!("{}: {e}", file.display())
        })?;
        Ok(cfg)
    }

    /// `config/vehicle.toml` and `config/gains.toml` under `dir`.
    pub fn load_dir(dir: &Path) -> anyhow::Result<StackConfig> {
        Self::load(&dir.join("vehicle.toml"), &dir.join("gains.toml"))
    }

    /// The repository's defaults, compiled in (the same text as `config/*.toml`).
    pub fn defaults() -> StackConfig {
        StackConfig {
            vehicle: parse_toml(DEFAULT_VEHICLE, "config/vehicle.toml").expect("default vehicle"),
            gains: parse_toml(DEFAULT_GAINS, "config/gains.toml").expect("default gains"),
        }
    }

    /// Physical sanity of the values (beyond their syntax).
    pub fn check(&self) -> anyhow::Result<()> {
        let v = &self.vehicle;
        let g = &self.gains;
        let positive = [
            ("vehicle.mass", v.mass),
            ("vehicle.arm_length", v.arm_length),
            ("vehicle.yaw_torque_ratio", v.yaw_torque_ratio),
            ("vehicle.pwm_slope", v.pwm_slope),
            ("vehicle.kappa", v.kappa),
            ("vehicle.gravity", v.gravity),
            (
                "gains.attitude_control.tau_rate",
                g.attitude_control
                    .tau_rate
                    .iter()
                    .cloned()
                    .fold(f64::INFINITY, f64::min),
            ),
            (
                "gains.attitude_control.tau_angle",
                g.attitude_control
                    .tau_angle
                    .iter()
                    .cloned()
                    .fold(f64::INFINITY, f64::min),
            ),
            ("gains.hover.tau_velocity", g.hover.tau_velocity),
            ("gains.hover.tau_position", g.hover.tau_position),
            ("gains.hover.height_omega_n", g.hover.height_omega_n),
            ("gains.mission.takeoff_height", g.mission.takeoff_height),
            ("gains.mission.land_speed", g.mission.land_speed),
            ("gains.calibration.window", g.calibration.window as f64),
            ("vehicle.motor_tau_up", v.motor_tau_up),
            ("vehicle.motor_tau_down", v.motor_tau_down),
            ("vehicle.battery_ref_v", v.battery_ref_v),
            (
                "gains.attitude_control.loop_delay_s",
                g.attitude_control.loop_delay_s,
            ),
            (
                "gains.height_flow.flow_loss_decay_s",
                g.height_flow.flow_loss_decay_s,
            ),
            ("gains.height_flow.range_gate_m", g.height_flow.range_gate_m),
            ("gains.hover.flow_hold_s", g.hover.flow_hold_s),
            ("gains.hover.flow_land_s", g.hover.flow_land_s),
            ("gains.battery.land_after_s", g.battery.land_after_s),
        ];
        for (k, x) in positive {
            if !(x.is_finite() && x > 0.0) {
                anyhow::bail!("key `{k}` must be a positive number, got {x}");
            }
        }
        for (k, x) in [
            (
                "gains.attitude_control.torque_trim_fraction",
                g.attitude_control.torque_trim_fraction,
            ),
            ("gains.hover.trim_authority", g.hover.trim_authority),
            ("gains.battery.filter", g.battery.filter),
            ("gains.attitude_estimator.rho", g.attitude_estimator.rho),
            ("gains.height_flow.height_mix", g.height_flow.height_mix),
            ("gains.height_flow.flow_mix", g.height_flow.flow_mix),
        ] {
            if !(0.0..=1.0).contains(&x) {
                anyhow::bail!("key `{k}` must lie in 0..1, got {x}");
            }
        }
        if v.inertia.iter().any(|i| !(i.is_finite() && *i > 0.0)) {
            anyhow::bail!("key `vehicle.inertia` must be three positive numbers");
        }
        let tf = &v.thrust_factor;
        if tf.iter().any(|p| {
            !(p[0].is_finite() && p[0] > 0.0 && p[1].is_finite() && p[1] > 0.2 && p[1] < 5.0)
        }) || tf.windows(2).any(|w| w[1][0] <= w[0][0])
        {
            anyhow::bail!(
                "key `vehicle.thrust_factor` must be [Ω, factor] points with Ω rising and factors in 0.2..5"
            );
        }
        let pm = g.attitude_control.phase_margin_deg;
        if !(pm.is_finite() && (0.0..80.0).contains(&pm)) {
            anyhow::bail!(
                "key `gains.attitude_control.phase_margin_deg` must lie in 0..80 deg, got {pm}"
            );
        }
        if g.attitude_control
            .torque_trim_s
            .iter()
            .any(|t| !(t.is_finite() && *t >= 0.0))
        {
            anyhow::bail!(
                "key `gains.attitude_control.torque_trim_s` must hold numbers ≥ 0 (0: off)"
            );
        }
        g.commander.check()?;
        g.mavlink.check()?;
        if g.mission.waypoints.len() > MAX_MISSION_WAYPOINTS {
            anyhow::bail!(
                "key `gains.mission.waypoints` holds at most {MAX_MISSION_WAYPOINTS} waypoints"
            );
        }
        for (i, w) in g.mission.waypoints.iter().enumerate() {
            if w.iter().any(|v| !v.is_finite()) || w[2] <= 0.0 || w[4] < 0.0 {
                anyhow::bail!(
                    "key `gains.mission.waypoints`: waypoint {} must be finite, height > 0, hold ≥ 0",
                    i + 1
                );
            }
            if !g.commander.inside([w[0], w[1], w[2]]) {
                anyhow::bail!(
                    "key `gains.mission.waypoints`: waypoint {} is outside the flight area (`gains.commander.fence_*`)",
                    i + 1
                );
            }
        }
        for (k, x) in [
            ("gains.hover.height_ki", g.hover.height_ki),
            ("gains.height_flow.min_squal", g.height_flow.min_squal),
            (
                "gains.height_flow.flow_outlier_counts",
                g.height_flow.flow_outlier_counts,
            ),
            ("gains.battery.land_v", g.battery.land_v),
            ("gains.mixer.lag_target_s", g.mixer.lag_target_s),
        ] {
            if !(x.is_finite() && x >= 0.0) {
                anyhow::bail!("key `{k}` must be a number ≥ 0, got {x}");
            }
        }
        Ok(())
    }

    /// The motors' lag as the attitude loops see it, s: the mean of up and down, each the
    /// identified one or, where that is slower, the mixer's `lag_target_s`.
    pub fn effective_motor_tau(&self) -> f64 {
        let t = self.gains.mixer.lag_target_s;
        let eff = |m: f64| if t > 0.0 { m.min(t) } else { m };
        0.5 * (eff(self.vehicle.motor_tau_up) + eff(self.vehicle.motor_tau_down))
    }

    /// The attitude loops' time constants for this vehicle: the configured ones, except on an
    /// axis where the vehicle's identified motor lag (mean of up and down) leaves the cascade
    /// less than `phase_margin_deg` ([`cascade_scale`]); that axis flies its rate and angle
    /// loops and its torque trim the smallest common factor slower that keeps the margin (the
    /// cascade keeps its shape).
    pub fn attitude_gains(&self) -> AttitudeGains {
        let ac = &self.gains.attitude_control;
        let lag = self.effective_motor_tau();
        let f: [f64; 3] = std::array::from_fn(|i| {
            cascade_scale(
                ac.tau_rate[i],
                ac.tau_angle[i],
                lag,
                ac.loop_delay_s,
                ac.phase_margin_deg,
            )
        });
        AttitudeGains {
            tau_rate: std::array::from_fn(|i| ac.tau_rate[i] * f[i]),
            tau_angle: std::array::from_fn(|i| ac.tau_angle[i] * f[i]),
            torque_trim_s: std::array::from_fn(|i| ac.torque_trim_s[i] * f[i]),
            motor_tau: lag,
            scale: f[0],
        }
    }
}

impl Vehicle {
    /// The thrust factor at rotor speed `omega` ([`Vehicle::thrust_factor`]).
    pub fn factor_at(&self, omega: f64) -> f64 {
        self.factor_and_slope_at(omega).0
    }

    /// The thrust factor at `omega` and its slope d factor / d omega there (0 beyond the
    /// table's ends; at a breakpoint, the slope of the segment below it).
    fn factor_and_slope_at(&self, omega: f64) -> (f64, f64) {
        let t = &self.thrust_factor;
        match t.len() {
            0 => (1.0, 0.0),
            _ if omega <= t[0][0] => (t[0][1], 0.0),
            n if omega >= t[n - 1][0] => (t[n - 1][1], 0.0),
            _ => {
                let i = t.windows(2).position(|w| omega <= w[1][0]).unwrap_or(0);
                let (a, b) = (t[i], t[i + 1]);
                // (the value in this order of operations: controller.py's port computes it so)
                let f = a[1] + (b[1] - a[1]) * (omega - a[0]) / (b[0] - a[0]);
                (f, (b[1] - a[1]) / (b[0] - a[0]))
            }
        }
    }

    /// Thrust of one rotor at `omega`, N.
    pub fn thrust_of(&self, omega: f64) -> f64 {
        self.kappa * omega * omega * self.factor_at(omega)
    }

    /// The rotor speed that gives thrust `t` (the inverse of [`Vehicle::thrust_of`]): Newton on
    /// the piecewise curve from the κΩ² guess, with the segment's own slope, until a step moves
    /// the speed by less than 1e-12 of it (two or three steps; at most eight). The mixer calls
    /// it for every rotor every tick.
    pub fn omega_for_thrust(&self, t: f64) -> f64 {
        let t = t.max(0.0);
        let mut om = (t / self.kappa).sqrt();
        if self.thrust_factor.is_empty() || t == 0.0 {
            return om;
        }
        for _ in 0..8 {
            let (f, slope) = self.factor_and_slope_at(om);
            let g = self.kappa * om * om * f - t;
            let dg = self.kappa * (2.0 * om * f + om * om * slope);
            if dg <= 0.0 {
                break;
            }
            let next = (om - g / dg).max(0.0);
            let settled = (next - om).abs() <= 1e-12 * om.max(1.0);
            om = next;
            if settled {
                break;
            }
        }
        om
    }

    /// Rotor speed at a PWM by the identified map (0 at or below the offset's stop).
    pub fn omega_of_pwm(&self, pwm: f64) -> f64 {
        ((pwm - self.pwm_offset) / self.pwm_slope).max(0.0)
    }
}

/// The attitude loops' time constants a vehicle flies ([`StackConfig::attitude_gains`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeGains {
    pub tau_rate: [f64; 3],
    pub tau_angle: [f64; 3],
    pub torque_trim_s: [f64; 3],
    /// The motors' lag as the loops see it ([`StackConfig::effective_motor_tau`]), s: the torque
    /// trim's model of how the commanded torque reaches the body.
    pub motor_tau: f64,
    /// The factor applied to the configured roll/pitch time constants (1: as configured).
    pub scale: f64,
}

impl StackConfig {
    /// Applies `section.key=value` overrides (for `swap --set` and sweeps); the value is TOML.
    pub fn with_overrides(&self, sets: &[String]) -> anyhow::Result<StackConfig> {
        let mut gains = toml::Table::try_from(&self.gains)?;
        let mut vehicle = toml::Table::try_from(&self.vehicle)?;
        for s in sets {
            let (key, value) = s
                .split_once('=')
                .ok_or_else(|| anyhow::anyhow!("override `{s}` is not key=value"))?;
            let value: toml::Value = toml::from_str::<toml::Table>(&format!("v = {value}"))
                .map_err(|e| anyhow::anyhow!("override `{s}`: bad value: {}", e.message()))?
                .remove("v")
                .unwrap();
            let mut parts: Vec<&str> = key.trim().split('.').collect();
            let table = if parts[0] == "vehicle" {
                parts.remove(0);
                &mut vehicle
            } else {
                if parts[0] == "gains" {
                    parts.remove(0);
                }
                &mut gains
            };
            let (last, path) = parts
                .split_last()
                .ok_or_else(|| anyhow::anyhow!("empty key in `{s}`"))?;
            let mut t = table;
            for p in path {
                t = t
                    .get_mut(*p)
                    .and_then(|v| v.as_table_mut())
                    .ok_or_else(|| anyhow::anyhow!("override `{s}`: no section `{p}`"))?;
            }
            if !t.contains_key(*last) {
                anyhow::bail!("override `{s}`: no key `{last}`");
            }
            t.insert(last.to_string(), value);
        }
        let cfg = StackConfig {
            vehicle: vehicle
                .try_into()
                .map_err(|e: toml::de::Error| anyhow::anyhow!("override: {}", e.message()))?,
            gains: gains
                .try_into()
                .map_err(|e: toml::de::Error| anyhow::anyhow!("override: {}", e.message()))?,
        };
        cfg.check()?;
        Ok(cfg)
    }

    /// The `section.key=value` overrides of a gains overlay (`--gains FILE`: a TOML file with
    /// some of gains.toml's sections and keys, e.g. `config/writeup-default.toml`), checked on
    /// `self`: an unknown key or a bad value is an error naming the file and the key. They apply
    /// before any `--set`.
    pub fn gains_file_overrides(&self, path: &Path) -> anyhow::Result<Vec<String>> {
        fn flatten(prefix: &str, t: &toml::Table, out: &mut Vec<String>) {
            for (k, v) in t {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                match v {
                    toml::Value::Table(sub) => flatten(&key, sub, out),
                    v => out.push(format!("{key}={v}")),
                }
            }
        }
        let table: toml::Table = load_toml(path)?;
        if let Some(k) = table.keys().find(|k| *k == "vehicle") {
            anyhow::bail!(
                "{}: section `{k}`: a gains file holds gains, the vehicle is vehicle.toml's",
                path.display()
            );
        }
        let mut sets = Vec::new();
        flatten("", &table, &mut sets);
        self.with_overrides(&sets)
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        Ok(sets)
    }

    /// Default location of the config folder: `$QUAD_CONFIG`, else `config/` of the repository.
    pub fn default_dir() -> PathBuf {
        std::env::var_os("QUAD_CONFIG")
            .map(PathBuf::from)
            .unwrap_or_else(|| PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../config")))
    }
}

pub const DEFAULT_VEHICLE: &str = include_str!("../../../config/vehicle.toml");
pub const DEFAULT_GAINS: &str = include_str!("../../../config/gains.toml");

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_parse_and_check() {
        let c = StackConfig::defaults();
        c.check().unwrap();
        assert_eq!(c.gains.attitude_estimator.rho, 0.002);
    }

    #[test]
    fn errors_name_file_and_key() {
        let bad = DEFAULT_GAINS.replace("rho = 0.002", "rhoo = 0.002");
        let e = parse_toml::<Gains>(&bad, "config/gains.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("config/gains.toml") && e.contains("rhoo"), "{e}");
        let missing = DEFAULT_VEHICLE.replace("kappa = ", "# kappa = ");
        let e = parse_toml::<Vehicle>(&missing, "v.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("v.toml") && e.contains("kappa"), "{e}");
        let wrong = DEFAULT_VEHICLE.replace("mass = 0.032", "mass = \"heavy\"");
        let e = parse_toml::<Vehicle>(&wrong, "v.toml")
            .unwrap_err()
            .to_string();
        let line = 1 + DEFAULT_VEHICLE
            .lines()
            .position(|l| l.starts_with("mass = "))
            .unwrap();
        assert!(
            e.contains(&format!("line {line}")) && e.contains("`mass`"),
            "{e}"
        );
        let wrong = DEFAULT_GAINS.replace("rho = 0.002", "rho = [1, 2]");
        let e = parse_toml::<Gains>(&wrong, "g.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("`attitude_estimator.rho`"), "{e}");
    }

    #[test]
    fn overrides_apply_and_reject_unknown_keys() {
        let c = StackConfig::defaults();
        let d = c
            .with_overrides(&["attitude_estimator.rho=0.05".into()])
            .unwrap();
        assert_eq!(d.gains.attitude_estimator.rho, 0.05);
        let d = c.with_overrides(&["vehicle.mass=0.04".into()]).unwrap();
        assert_eq!(d.vehicle.mass, 0.04);
        assert!(c
            .with_overrides(&["attitude_estimator.rhoo=0.05".into()])
            .is_err());
        assert!(c
            .with_overrides(&["attitude_estimator.rho=7".into()])
            .is_err());
        assert!(c
            .with_overrides(&["attitude_estimator.rho".into()])
            .is_err());
    }

    /// The write-up's parameter sets apply as gains overlays, in the framework's convention
    /// (both mix weights on the measurement); a bad key names the file and the key.
    #[test]
    fn writeup_gains_files_apply_and_bad_keys_name_the_file() {
        let c = StackConfig::defaults();
        let dir = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../config"));
        let d = dir.join("writeup-default.toml");
        let g = c
            .with_overrides(&c.gains_file_overrides(&d).unwrap())
            .unwrap()
            .gains;
        assert_eq!(g.attitude_control.tau_rate, [0.04, 0.04, 0.1]);
        assert_eq!(g.attitude_control.tau_angle, [0.12, 0.12, 0.2]);
        assert_eq!(
            (g.height_flow.height_mix, g.height_flow.flow_mix),
            (0.3, 0.1)
        );
        assert_eq!(g.hover.tau_velocity, 1.0);
        assert!(!g.hover.position_hold && g.hover.height_ki == 0.0);
        let t = dir.join("writeup-tuned.toml");
        let g = c
            .with_overrides(&c.gains_file_overrides(&t).unwrap())
            .unwrap()
            .gains;
        assert_eq!(g.attitude_control.tau_rate, [0.035, 0.035, 0.15]);
        assert_eq!(g.attitude_control.tau_angle, [0.097, 0.097, 0.2]);
        assert_eq!(
            (g.height_flow.height_mix, g.height_flow.flow_mix),
            (0.3, 0.7)
        );
        let tmp = std::env::temp_dir().join(format!("gains-overlay-{}", std::process::id()));
        std::fs::create_dir_all(&tmp).unwrap();
        for (text, key) in [
            ("[height_flow]\nflow_smoothing = 0.7\n", "flow_smoothing"),
            ("[height_flow]\nflow_mix = 1.5\n", "flow_mix"),
            ("[hoverr]\ntau_velocity = 1.0\n", "hoverr"),
            ("[vehicle]\nmass = 0.03\n", "vehicle"),
        ] {
            let f = tmp.join("bad-gains.toml");
            std::fs::write(&f, text).unwrap();
            let e = c.gains_file_overrides(&f).unwrap_err().to_string();
            assert!(
                e.contains("bad-gains.toml") && e.contains(key),
                "{key}: {e}"
            );
        }
        std::fs::remove_dir_all(&tmp).ok();
    }

    #[test]
    fn nonsense_values_are_refused() {
        let c = StackConfig::defaults();
        let mut bad = c.clone();
        bad.vehicle.mass = f64::NAN;
        assert!(bad
            .check()
            .unwrap_err()
            .to_string()
            .contains("vehicle.mass"));
    }

    #[test]
    fn omega_for_thrust_inverts_the_piecewise_thrust_curve() {
        let v = StackConfig::defaults().vehicle;
        assert!(v.thrust_factor.len() > 2, "the shipped curve has segments");
        let (lo, hi) = (
            v.thrust_factor[0][0],
            v.thrust_factor[v.thrust_factor.len() - 1][0],
        );
        // below, on and between the breakpoints, and beyond the table's ends
        let mut omegas: Vec<f64> = v.thrust_factor.iter().map(|p| p[0]).collect();
        omegas.extend((0..=200).map(|i| 0.5 * lo + (1.2 * hi - 0.5 * lo) * i as f64 / 200.0));
        for om in omegas {
            let t = v.thrust_of(om);
            let back = v.omega_for_thrust(t);
            assert!(
                (v.thrust_of(back) - t).abs() <= 1e-12 * t,
                "thrust {t} at {om} rad/s: {back} rad/s gives {}",
                v.thrust_of(back)
            );
            assert!((back - om).abs() <= 1e-9 * om, "{om} -> {back}");
        }
        assert_eq!(v.omega_for_thrust(0.0), 0.0);
        assert_eq!(v.omega_for_thrust(-1.0), 0.0);
    }
}
