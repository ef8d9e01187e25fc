//! Message contracts of the quadrotor pipeline.
//!
//! Everything two processes must agree on lives here and only here: the message types (fixed
//! layout, `#[repr(C)]`, zero-copy), their versioned type names, the topic table (name, rate,
//! QoS), the base rate and the stage names. A process opens services from [`TOPICS`] and from
//! nowhere else.
//!
//! Layout rules, checked by the tests at the bottom of this file:
//! * every field is 8 bytes wide or an array of 8-byte words, so a message has no implicit padding
//!   and its bytes are also its CDR body (used by the recorder);
//! * the type name carries a layout version (`quad.RawImu.v1`); a change of layout must bump it,
//!   so that a stale binary fails to open the service with an error naming both versions.

use iceoryx2::prelude::*;

pub mod python;
pub mod schema;
pub mod topics;
pub use schema::{Field, FieldKind, Schema};
pub use topics::*;

/// Base tick rate of the pipeline (the control loop), in Hz.
pub const BASE_RATE_HZ: u32 = 500;
/// Base tick period in nanoseconds.
pub const TICK_NS: u64 = 1_000_000_000 / BASE_RATE_HZ as u64;
/// Base tick period in seconds.
pub const TICK_S: f64 = 1.0 / BASE_RATE_HZ as f64;
/// Standard gravity used for the accelerometer's raw unit ("g").
pub const G0: f64 = 9.80665;

/// Sim time (ns) of a tick.
pub const fn tick_time_ns(tick: u64) -> u64 {
    tick * TICK_NS
}

schema_struct! {
/// Header carried by every message: the tick and sim time of the plant sample it derives from,
/// the instance that published it, and that instance's sequence number on this topic.
#[repr(C)]
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("quad.Header.v1")]
pub struct Header {
    pub tick: u64,
    pub sim_time_ns: u64,
    pub instance_id: u64,
    pub seq: u64,
}
}

impl Header {
    pub fn at(tick: u64) -> Self {
        Header {
            tick,
            sim_time_ns: tick_time_ns(tick),
            instance_id: 0,
            seq: 0,
        }
    }
}

/// A message that travels on exactly one topic of the table.
pub trait Message:
    ZeroCopySend + Copy + core::fmt::Debug + Default + Send + schema::Schema + 'static
{
    /// The topic this type travels on.
    const TOPIC: &'static TopicSpec;
    fn header(&self) -> &Header;
    fn header_mut(&mut self) -> &mut Header;
    /// The bounds [`Message::validate`] checks, field by field (the stack's messages: their
    /// whole rule, which the Python messages carry too, `flightctl schema --python`).
    const LIMITS: &'static [Limit] = &[];
    /// Rejects NaN, ±Inf and physically absurd values. Consumers call this on every input.
    fn validate(&self) -> Result<(), Invalid>;
    /// The versioned type name checked by iceoryx2 when a service is opened.
    fn versioned_name() -> &'static str {
        // SAFETY: the derive only returns a static string.
        unsafe { <Self as ZeroCopySend>::type_name() }
    }
}

/// Why a message was rejected.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Invalid {
    pub field: &'static str,
    pub value: f64,
}

impl core::fmt::Display for Invalid {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "field `{}` has invalid value {}", self.field, self.value)
    }
}
impl std::error::Error for Invalid {}

fn check(field: &'static str, v: f64, limit: f64) -> Result<(), Invalid> {
    if v.is_finite() && v.abs() <= limit {
        Ok(())
    } else {
        Err(Invalid { field, value: v })
    }
}

fn check_all(field: &'static str, v: &[f64], limit: f64) -> Result<(), Invalid> {
    v.iter().try_for_each(|x| check(field, *x, limit))
}

/// One bound of a message's validation: every value of `field` (an f64 or an array of them)
/// must be finite with `|v| <= limit`; a violation is reported under `label`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limit {
    pub field: &'static str,
    pub label: &'static str,
    pub limit: f64,
}

/// The f64 values of a field (a scalar or an array), for [`Limit`]s.
pub trait Values {
    fn values(&self) -> &[f64];
}
impl Values for f64 {
    fn values(&self) -> &[f64] {
        core::slice::from_ref(self)
    }
}
impl<const N: usize> Values for [f64; N] {
    fn values(&self) -> &[f64] {
        self
    }
}

/// `impl Message` for a message type on its topic, validated by its list of bounds
/// (`field: limit` or `field as "label": limit`), in order.
macro_rules! message {
    ($ty:ident, $topic:ident, [$($field:ident $(as $label:literal)?: $limit:expr),* $(,)?]) => {
        impl Message for $ty {
            const TOPIC: &'static TopicSpec = &$topic;
            const LIMITS: &'static [Limit] = &[$(Limit {
                field: stringify!($field),
                label: message!(@label $field $($label)?),
                limit: $limit,
            }),*];
            fn header(&self) -> &Header {
                &self.header
            }
            fn header_mut(&mut self) -> &mut Header {
                &mut self.header
            }
            fn validate(&self) -> Result<(), Invalid> {
                $(check_all(message!(@label $field $($label)?), Values::values(&self.$field), $limit)?;)*
                Ok(())
            }
        }
    };
    (@label $field:ident) => { stringify!($field) };
    (@label $field:ident $label:literal) => { $label };
}

// (after `message!`, which it uses)
pub mod command;
pub use command::*;

// ---------------------------------------------------------------------------------------------
// Plant → stack
// ---------------------------------------------------------------------------------------------

schema_struct! {
/// Raw IMU sample in sensor units and sensor axes: gyro in deg/s, accelerometer in g.
/// Sampled at 1 kHz inside the plant, delivered at the base rate as the mean of the two samples.
#[repr(C)]
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("quad.RawImu.v1")]
pub struct RawImu {
    pub header: Header,
    pub gyro_dps: [f64; 3],
    pub accel_g: [f64; 3],
}
}
message!(RawImu, RAW_IMU, [gyro_dps: 1.0e5, accel_g: 1.0e3]);

/// Range sensor status codes.
pub mod range_status {
    pub const VALID: u64 = 0;
    /// Below the sensor's minimum distance.
    pub const TOO_LOW: u64 = 1;
    /// Beyond the sensor's maximum distance.
    pub const OUT_OF_RANGE: u64 = 2;
    /// The sensor is silent: the sample carries no measurement (lockstep still sends one on
    /// every due tick).
    pub const NO_DATA: u64 = 3;
}

schema_struct! {
/// Time-of-flight range along body −z, in metres.
#[repr(C)]
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("quad.Range.v1")]
pub struct Range {
    pub header: Header,
    pub distance_m: f64,
    /// One of [`range_status`].
    pub status: u64,
}
}
message!(Range, RANGE, [distance_m: 100.0]);

schema_struct! {
/// Optical flow over one window: integer counts, delivered also in rad/s.
/// Convention: σ1 = ω_y − v_bx/Δ, σ2 = −ω_x − v_by/Δ.
#[repr(C)]
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("quad.Flow.v2")]
pub struct Flow {
    pub header: Header,
    pub flow_rad_s: [f64; 2],
    pub window_s: f64,
    pub counts: [i64; 2],
    /// 1 when the sensor tracked the surface over the window, else 0 (no motion reported).
    pub valid: u64,
    /// Surface quality (SQUAL-like, 0..255: the number of features tracked); 0 when not valid.
    pub squal: u64,
}
}
message!(Flow, FLOW, [flow_rad_s: 1.0e3, window_s: 1.0]);

/// Event bits in [`Truth::events`].
pub mod truth_events {
    pub const COLLISION: u64 = 1;
    pub const CRASH: u64 = 2;
    pub const TOUCHDOWN: u64 = 4;
    pub const LIFTOFF: u64 = 8;
    /// The plant stops after this sample.
    pub const END: u64 = 16;
}

schema_struct! {
/// Ground truth of the plant. Never read by the stack; for recording and scoring only.
#[repr(C)]
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("quad.Truth.v1")]
pub struct Truth {
    pub header: Header,
    /// World position (x forward, y left, z up), m.
    pub position: [f64; 3],
    /// World velocity, m/s.
    pub velocity: [f64; 3],
    /// Attitude quaternion body→world (w, x, y, z).
    pub quaternion: [f64; 4],
    /// Roll, pitch, yaw (ZYX Euler), rad.
    pub euler: [f64; 3],
    /// Body rates, rad/s.
    pub body_rates: [f64; 3],
    /// Rotor speeds, rad/s.
    pub rotor_speed: [f64; 4],
    /// Thrust per rotor, N.
    pub rotor_thrust: [f64; 4],
    /// Speed at the last impact (collision or touchdown), m/s.
    pub impact_speed: f64,
    pub on_ground: u64,
    /// Bits of [`truth_events`] raised at this sample (collision, crash, ...).
    pub events: u64,
}
}
message!(Truth, TRUTH, []);

/// Battery sample status codes.
pub mod battery_status {
    pub const VALID: u64 = 0;
    /// The sensor is silent: the sample carries no measurement.
    pub const NO_DATA: u64 = 3;
}

schema_struct! {
/// The battery's terminal voltage as the vehicle's power management measures it.
#[repr(C)]
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("quad.Battery.v1")]
pub struct Battery {
    pub header: Header,
    /// Terminal voltage (under load), V.
    pub voltage_v: f64,
    /// One of [`battery_status`].
    pub status: u64,
}
}
message!(Battery, BATTERY, [voltage_v: 100.0]);

schema_struct! {
/// Rotor tachometer of the motor-stand rig.
#[repr(C)]
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("quad.Tachometer.v1")]
pub struct Tachometer {
    pub header: Header,
    pub rotor_speed: [f64; 4],
}
}
message!(Tachometer, TACHOMETER, [rotor_speed: 1.0e5]);

// ---------------------------------------------------------------------------------------------
// Stack
// ---------------------------------------------------------------------------------------------

/// Calibration states of the sensor frontend.
pub mod cal_state {
    /// Collecting a stationary window.
    pub const COLLECTING: u64 = 0;
    /// Bias valid: the stack may arm.
    pub const VALID: u64 = 1;
}

schema_struct! {
/// Calibrated IMU in SI units and body axes, with the frontend's calibration state.
#[repr(C)]
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("quad.ImuCal.v1")]
pub struct ImuCal {
    pub header: Header,
    /// Bias-corrected body rates, rad/s.
    pub gyro: [f64; 3],
    /// Specific force, body axes, m/s².
    pub accel: [f64; 3],
    /// Gyro bias in use (rad/s).
    pub gyro_bias: [f64; 3],
    /// Running sums over the current still window (for resume): Σω, Σω².
    pub win_sum: [f64; 3],
    pub win_sumsq: [f64; 3],
    /// Accelerometer magnitude min / max over the window, m/s².
    pub win_acc_min: f64,
    pub win_acc_max: f64,
    pub win_count: u64,
    /// Times the still window was restarted because the vehicle moved.
    pub restarts: u64,
    /// One of [`cal_state`].
    pub cal_state: u64,
}
}
message!(ImuCal, IMU, [gyro: 1.0e3, accel: 1.0e4, gyro_bias: 10.0]);

schema_struct! {
/// Attitude estimate with the filter's full state.
#[repr(C)]
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("quad.Attitude.v1")]
pub struct AttitudeEst {
    pub header: Header,
    /// Roll, pitch, yaw, rad.
    pub euler: [f64; 3],
    /// Body rates used, rad/s.
    pub rates: [f64; 3],
    /// Roll and pitch from the accelerometer alone, rad.
    pub accel_angles: [f64; 2],
    /// Mixing weight ρ of the complementary filter in use.
    pub rho: f64,
    /// 0: gyro only, 1: complementary.
    pub mode: u64,
    /// 1 once the sensor frontend's calibration was valid.
    pub valid: u64,
}
}
message!(AttitudeEst, ATTITUDE, [euler: 1.0e4, rates: 1.0e3, accel_angles: 1.0e4, rho: 1.0]);

schema_struct! {
/// Height, vertical and horizontal velocity, dead-reckoned position.
#[repr(C)]
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("quad.HeightFlow.v2")]
pub struct HeightEst {
    pub header: Header,
    /// Height above the floor, m.
    pub height: f64,
    /// Vertical velocity, m/s.
    pub vz: f64,
    /// Horizontal velocity in the body-yaw frame, m/s.
    pub v_body: [f64; 2],
    /// Dead-reckoned horizontal position, world frame, m.
    pub position: [f64; 2],
    /// Last tilt-corrected range measurement and the raw range, m.
    pub h_meas: f64,
    pub range_raw: f64,
    /// Last velocity measured from flow (before smoothing), m/s.
    pub v_flow_meas: [f64; 2],
    pub last_range_tick: u64,
    pub last_flow_tick: u64,
    pub range_rejected: u64,
    pub flow_rejected: u64,
    /// 1 once a valid range measurement was fused.
    pub height_valid: u64,
    /// Quality of the last flow sample.
    pub flow_squal: u64,
    /// Flow samples rejected as outliers, range measurements rejected by the innovation gate.
    pub flow_outliers: u64,
    pub range_outliers: u64,
    /// Range measurements in a row beyond the gate (the gate re-acquires at a threshold).
    pub range_gate_run: u64,
}
}
message!(HeightEst, HEIGHT, [height: 1.0e3, vz: 1.0e3, v_body: 1.0e3, position: 1.0e4]);

/// Mission phases of the commander.
pub mod phase {
    pub const WAIT_CAL: u64 = 0;
    pub const SPIN_UP: u64 = 1;
    pub const TAKE_OFF: u64 = 2;
    pub const HOVER: u64 = 3;
    pub const LAND: u64 = 4;
    pub const LANDED: u64 = 5;
    /// Calibrated, on the ground, motors off: waiting for a command (`mission.start =
    /// "commanded"`, or after a commanded landing).
    pub const IDLE: u64 = 6;
    /// On the ground with the motors at idle, waiting for a take-off.
    pub const ARMED: u64 = 7;
    pub const NAMES: [&str; 8] = [
        "wait_cal", "spin_up", "take_off", "hover", "land", "landed", "idle", "armed",
    ];
}

/// Who gives the commander its targets ([`Setpoint::mode`]).
pub mod mode {
    /// The mission of the configuration: take off, fly its waypoints or hover its time, land.
    pub const MISSION: u64 = 0;
    /// Commands: the vehicle holds its last target until the next one.
    pub const COMMANDED: u64 = 1;
    pub const NAMES: [&str; 2] = ["mission", "commanded"];
}

/// Why the commander is landing ([`Setpoint::land_reason`]).
pub mod land_reason {
    /// The mission's own landing (or not landing yet).
    pub const MISSION: u64 = 0;
    /// The battery's filtered voltage stayed below the threshold.
    pub const LOW_BATTERY: u64 = 1;
    /// The optical flow was lost for too long.
    pub const FLOW_LOST: u64 = 2;
    pub const NAMES: [&str; 3] = ["mission", "low_battery", "flow_lost"];
}

schema_struct! {
/// The commander's setpoint and state.
#[repr(C)]
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("quad.Setpoint.v4")]
pub struct Setpoint {
    pub header: Header,
    pub height: f64,
    /// Horizontal position to hold (world), m.
    pub position: [f64; 2],
    pub yaw: f64,
    /// Scripted attitude override (roll, pitch) for experiments, rad; used when `override_att`.
    pub attitude: [f64; 2],
    /// Altitude integrator state (thrust trim, m/s²).
    pub alt_integral: f64,
    /// Position-hold integrator state (horizontal acceleration trim, body-yaw frame, m/s²).
    pub pos_integral: [f64; 2],
    /// One of [`phase`].
    pub phase: u64,
    /// Tick at which the current phase began.
    pub phase_tick: u64,
    pub override_att: u64,
    pub armed: u64,
    /// The rate loop's torque trim, as angular acceleration (body axes, rad/s²), and its
    /// observer's state: the low-passed body rates (rad/s), the angular acceleration the motors
    /// were commanded delayed by their lag, and that low-passed (rad/s²).
    pub torque_trim: [f64; 3],
    pub trim_rates: [f64; 3],
    pub trim_applied: [f64; 3],
    pub trim_applied_lp: [f64; 3],
    /// The commander's filtered battery voltage (0 before the first sample), V.
    pub battery_v: f64,
    /// Tick since which the filtered voltage is below the landing threshold (0: not below).
    pub low_battery_tick: u64,
    /// One of [`land_reason`].
    pub land_reason: u64,
    /// One of [`mode`].
    pub mode: u64,
    /// The id of the last command applied (accepted or refused).
    pub last_command: u64,
    /// Where the setpoint is going (x, y, height), at `speed` m/s; `position` and `height`
    /// move towards it tick by tick.
    pub target: [f64; 3],
    pub speed: f64,
    /// A velocity command: world-frame velocity, until this tick (0: none).
    pub velocity: [f64; 3],
    pub velocity_until: u64,
    /// The setpoint's own velocity (world frame, m/s): it speeds up and slows down at
    /// `commander.accel` at most, and it is the velocity loop's feed-forward.
    pub guide_v: [f64; 3],
    /// The mission's waypoints (x, y, height, yaw, hold s), the first `mission_len`; the one
    /// flown to; the tick the vehicle reached it (0: not yet).
    pub mission_len: u64,
    pub mission_index: u64,
    pub mission_reached: u64,
    pub wp_x: [f64; MAX_WAYPOINTS],
    pub wp_y: [f64; MAX_WAYPOINTS],
    pub wp_z: [f64; MAX_WAYPOINTS],
    pub wp_yaw: [f64; MAX_WAYPOINTS],
    pub wp_hold: [f64; MAX_WAYPOINTS],
}
}
message!(Setpoint, SETPOINT, [height: 1.0e3, position: 1.0e4, yaw: 1.0e4]);

schema_struct! {
/// Output of the outer loops: desired attitude and total thrust.
#[repr(C)]
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("quad.AttitudeCmd.v1")]
pub struct AttitudeCmd {
    pub header: Header,
    /// Desired roll, pitch, yaw, rad.
    pub euler: [f64; 3],
    /// Desired body rates from the angle loop, rad/s.
    pub rates: [f64; 3],
    /// Commanded horizontal acceleration (yaw frame) and vertical acceleration, m/s².
    pub accel: [f64; 3],
    /// Total thrust, N.
    pub thrust: f64,
}
}
message!(AttitudeCmd, ATTITUDE_CMD, [euler: 1.0e3, thrust: 1.0e3]);

schema_struct! {
/// Total thrust and body moments for the mixer.
#[repr(C)]
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("quad.ThrustMoments.v1")]
pub struct ThrustMoments {
    pub header: Header,
    /// Total thrust, N.
    pub thrust: f64,
    /// Body moments, N·m.
    pub moments: [f64; 3],
    pub armed: u64,
    pub phase: u64,
}
}
message!(ThrustMoments, THRUST_MOMENTS, [thrust: 100.0, moments: 10.0]);

/// Bits of [`MotorPwm::flags`].
pub mod motor_flags {
    pub const ARMED: u64 = 1;
    /// Holding the last command (input stale).
    pub const HOLD: u64 = 2;
    /// Levelling out and descending (input stale for longer).
    pub const DESCEND: u64 = 4;
    /// Motors stopped by failsafe.
    pub const STOPPED: u64 = 8;
    /// Desaturation changed the command.
    pub const SATURATED: u64 = 16;
    /// The commander has landed: the mission is over (the plant ends the run).
    pub const MISSION_DONE: u64 = 32;
}

schema_struct! {
/// PWM per motor, 0..255 (≤ 0 stops the rotor).
#[repr(C)]
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("quad.MotorPwm.v3")]
pub struct MotorPwm {
    pub header: Header,
    pub pwm: [f64; 4],
    /// Per-motor thrust the mixer asked for after desaturation, N.
    pub thrust: [f64; 4],
    /// The rotor speeds the mixer's model of the motors' lag expects after this command, rad/s
    /// (the state of its lag compensation; 0 without one).
    pub rotor_speed: [f64; 4],
    pub flags: u64,
    /// PWM values clamped to 0..255 since start.
    pub clamped: u64,
    /// The mixer's filtered battery voltage (0 before the first sample), V.
    pub battery_v: f64,
    /// The battery compensation applied: PWM scaled by this (1: none).
    pub compensation: f64,
}
}
message!(MotorPwm, MOTOR_PWM, [pwm: 1.0e4, thrust: 1.0e3]);

// ---------------------------------------------------------------------------------------------
// Infrastructure
// ---------------------------------------------------------------------------------------------

/// Lifecycle event codes of [`StageStatus`].
pub mod lifecycle {
    pub const START: u64 = 0;
    pub const HEARTBEAT: u64 = 1;
    pub const EXIT: u64 = 2;
    pub const RESTART: u64 = 3;
    pub const SWAP: u64 = 4;
    pub const REJECTED_INPUT: u64 = 5;
    /// A shadow instance is in step with the instance it replaces (`status` = that instance's
    /// id); the old one answers with [`SWAP`] (`status` = the hand-over tick) and exits.
    pub const SWAP_READY: u64 = 6;
    /// A swap did not happen (`text` says why); the old instance keeps flying.
    pub const SWAP_FAILED: u64 = 7;
    /// The mixer's failsafe changed state (`text`: Hold, Descend or Stop).
    pub const FAILSAFE: u64 = 8;
    /// The plant measured the lockstep hand-over on the stages' shared CPU (`text`:
    /// `handover=sleep|yield sleep_tick_us=… yield_tick_us=…`; `runtime::handover`).
    pub const HANDOVER: u64 = 9;
    /// The commander lands: its filtered battery voltage stayed below the threshold.
    pub const LOW_BATTERY: u64 = 10;
    /// The commander lands: the optical flow was lost for too long.
    pub const FLOW_LOST: u64 = 11;
    pub const NAMES: [&str; 12] = [
        "start",
        "heartbeat",
        "exit",
        "restart",
        "swap",
        "rejected_input",
        "swap_ready",
        "swap_failed",
        "failsafe",
        "handover",
        "low_battery",
        "flow_lost",
    ];
}

schema_struct! {
/// Lifecycle event / heartbeat of a stage instance.
#[repr(C)]
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("quad.StageStatus.v1")]
pub struct StageStatus {
    pub header: Header,
    /// Index into [`STAGES`].
    pub stage: u64,
    /// One of [`lifecycle`].
    pub event: u64,
    pub pid: u64,
    /// Exit status (for EXIT), else 0.
    pub status: i64,
    pub steps: u64,
    pub rejected: u64,
    pub layout_version: u64,
    /// Free text (NUL padded), e.g. the binary path or the rejection reason.
    pub text: [u64; 8],
}
}
message!(StageStatus, STAGE_STATUS, []);

impl StageStatus {
    pub fn set_text(&mut self, s: &str) {
        let mut bytes = [0u8; 64];
        let n = s.len().min(63);
        bytes[..n].copy_from_slice(&s.as_bytes()[..n]);
        for (i, w) in self.text.iter_mut().enumerate() {
            *w = u64::from_le_bytes(bytes[i * 8..i * 8 + 8].try_into().unwrap());
        }
    }
    pub fn text(&self) -> String {
        let bytes: Vec<u8> = self.text.iter().flat_map(|w| w.to_le_bytes()).collect();
        let end = bytes.iter().position(|b| *b == 0).unwrap_or(bytes.len());
        String::from_utf8_lossy(&bytes[..end]).into_owned()
    }
}

schema_struct! {
/// Acknowledgement of an observer (monitor, recorder): every sample up to `header.tick` consumed.
/// In lockstep the plant never runs more than [`OBSERVER_WINDOW`] ticks ahead of it.
#[repr(C)]
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("quad.ObserverAck.v1")]
pub struct ObserverAck {
    pub header: Header,
    pub lost: u64,
}
}
message!(ObserverAck, OBSERVER_ACK, []);

/// How far (in ticks) the plant may run ahead of the slowest observer in lockstep. Observers'
/// subscriber buffers hold 2 × this + 8 samples (within every topic's `max_buffer`, 512), so no
/// sample is ever overwritten. A wide window lets the recorder's bursts hold the plant up less often (~15 ms a
/// 125 s flight, ~50 ms at 120 ticks; lockstep with the recorder ~3 % faster), for ~0.9 MB more
/// shared memory in use (the segments are sized by `max_buffer`). It relies on the launcher
/// starting the plant only once every observer has started (`launcher::wait_started`):
/// otherwise the plant can stall 2 s at the window's first tick.
pub const OBSERVER_WINDOW: u64 = 248;

/// Layout version of the whole message set (bumped with any `.vN` above).
pub const LAYOUT_VERSION: u64 = 3;

#[cfg(test)]
mod tests;

// ---------------------------------------------------------------------------------------------
// Supervisor control (request-response, `CONTROL_SERVICE`)
// ---------------------------------------------------------------------------------------------

/// Commands of [`ControlRequest::command`].
pub mod control {
    pub const STATUS: u64 = 0;
    pub const RESTART: u64 = 1;
    pub const STOP: u64 = 2;
    /// Hot-swap a stage; the request's text is JSON `{"bin": path|null, "sets": ["k=v", ...]}`.
    pub const SWAP: u64 = 3;
    /// A command to the commander; the text is the JSON of `flightctl::command::CommandText`,
    /// the answer's `{"id": N, "apply_tick": T}`.
    pub const COMMAND: u64 = 4;
    pub const NAMES: [&str; 5] = ["status", "restart", "stop", "swap", "command"];
}

/// iceoryx2 request-response service of the supervisor.
pub const CONTROL_SERVICE: &str = "quad/control";

schema_struct! {
/// A request to the running supervisor.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("quad.ControlRequest.v2")]
pub struct ControlRequest {
    pub command: u64,
    /// Index into [`STAGES`] (restart, swap).
    pub stage: u64,
    /// Length of `text` in bytes.
    pub len: u64,
    /// Arguments as JSON text (swap), NUL padded.
    pub text: [u64; 128],
}
}

impl Default for ControlRequest {
    fn default() -> Self {
        ControlRequest {
            command: 0,
            stage: 0,
            len: 0,
            text: [0; 128],
        }
    }
}

impl ControlRequest {
    /// A request with a text argument; `None` when the text does not fit (1024 bytes).
    pub fn with_text(command: u64, stage: u64, text: &str) -> Option<Self> {
        let bytes = text.as_bytes();
        if bytes.len() > 128 * 8 {
            return None;
        }
        let mut r = ControlRequest {
            command,
            stage,
            len: bytes.len() as u64,
            ..Default::default()
        };
        let mut buf = vec![0u8; 128 * 8];
        buf[..bytes.len()].copy_from_slice(bytes);
        for (i, w) in r.text.iter_mut().enumerate() {
            *w = u64::from_le_bytes(buf[i * 8..i * 8 + 8].try_into().unwrap());
        }
        Some(r)
    }
    pub fn text(&self) -> String {
        let bytes: Vec<u8> = self.text.iter().flat_map(|w| w.to_le_bytes()).collect();
        String::from_utf8_lossy(&bytes[..(self.len as usize).min(bytes.len())]).into_owned()
    }
}

schema_struct! {
/// The supervisor's answer: ok flag and a JSON text (status table or error).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("quad.ControlResponse.v1")]
pub struct ControlResponse {
    pub ok: u64,
    pub len: u64,
    pub text: [u64; 512],
}
}

impl Default for ControlResponse {
    fn default() -> Self {
        ControlResponse {
            ok: 0,
            len: 0,
            text: [0; 512],
        }
    }
}

impl ControlResponse {
    pub fn new(ok: bool, text: &str) -> Self {
        let mut r = ControlResponse {
            ok: ok as u64,
            ..Default::default()
        };
        let bytes = text.as_bytes();
        let n = bytes.len().min(512 * 8);
        let mut buf = vec![0u8; 512 * 8];
        buf[..n].copy_from_slice(&bytes[..n]);
        for (i, w) in r.text.iter_mut().enumerate() {
            *w = u64::from_le_bytes(buf[i * 8..i * 8 + 8].try_into().unwrap());
        }
        r.len = n as u64;
        r
    }
    pub fn text(&self) -> String {
        let bytes: Vec<u8> = self.text.iter().flat_map(|w| w.to_le_bytes()).collect();
        String::from_utf8_lossy(&bytes[..(self.len as usize).min(bytes.len())]).into_owned()
    }
}

/// The bytes of a message (its fixed `#[repr(C)]` layout, no padding).
pub fn as_bytes<T: Message>(m: &T) -> &[u8] {
    // SAFETY: messages are repr(C) structs of 8-byte plain-data words with no padding (checked by
    // the layout and schema tests), so every byte is initialised.
    unsafe { core::slice::from_raw_parts((m as *const T) as *const u8, core::mem::size_of::<T>()) }
}

/// A message from its bytes; `None` when the length is not the message's size.
pub fn from_bytes<T: Message>(b: &[u8]) -> Option<T> {
    if b.len() != core::mem::size_of::<T>() {
        return None;
    }
    let mut m = T::default();
    // SAFETY: T is plain data of exactly this many bytes; every bit pattern of its u64/i64/f64
    // words is a valid value.
    unsafe { core::ptr::copy_nonoverlapping(b.as_ptr(), (&mut m as *mut T) as *mut u8, b.len()) };
    Some(m)
}
