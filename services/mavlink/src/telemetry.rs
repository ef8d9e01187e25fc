//! What the vehicle tells a ground station, built from the stack's newest outputs (its
//! estimates and its commander's state, never the plant's truth) and converted to MAVLink's
//! frames by [`super::ned`]. Pure: the same outputs give the same messages.

use super::modes::Mode;
use super::ned;
use ::mavlink::dialects::common::*;
use ipc_types::*;

/// The newest output of each topic the bridge reports.
#[derive(Debug, Default, Clone)]
pub struct Latest {
    pub imu: Option<ImuCal>,
    pub attitude: Option<AttitudeEst>,
    pub height: Option<HeightEst>,
    pub setpoint: Option<Setpoint>,
    pub range: Option<Range>,
    pub flow: Option<Flow>,
}

/// The sensors SYS_STATUS reports.
fn sensors() -> MavSysStatusSensor {
    MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_GYRO
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_ACCEL
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_LASER_POSITION
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_OPTICAL_FLOW
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_BATTERY
        | MavSysStatusSensor::MAV_SYS_STATUS_PREARM_CHECK
}

/// Milliseconds since the start of the flight (the plant's time, in either clock).
fn boot_ms(h: &Header) -> u32 {
    (h.tick as f64 * TICK_S * 1e3) as u32
}

fn flying(phase: u64) -> bool {
    matches!(
        phase,
        phase::SPIN_UP | phase::TAKE_OFF | phase::HOVER | phase::LAND
    )
}

/// Whether the motors run: armed, and not yet down after the landing.
pub fn armed(l: &Latest) -> bool {
    l.setpoint
        .is_some_and(|s| s.armed != 0 && s.phase != phase::LANDED)
}

/// HEARTBEAT: a quadrotor flown by a PX4-compatible autopilot (MAV_AUTOPILOT_PX4: the
/// custom mode in PX4's layout, [`super::modes`]), the armed bit set while the motors run,
/// guided while it takes commands.
pub fn heartbeat(l: &Latest, flight_mode: Mode) -> MavMessage {
    let (phase, mode) = l
        .setpoint
        .map_or((phase::WAIT_CAL, mode::MISSION), |s| (s.phase, s.mode));
    let armed = armed(l);
    let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        | MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED;
    if armed {
        base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
    }
    base |= if mode == mode::COMMANDED {
        MavModeFlag::MAV_MODE_FLAG_GUIDED_ENABLED
    } else {
        MavModeFlag::MAV_MODE_FLAG_AUTO_ENABLED
    };
    let status = match phase {
        phase::WAIT_CAL => MavState::MAV_STATE_CALIBRATING,
        p if flying(p) || armed => MavState::MAV_STATE_ACTIVE,
        _ => MavState::MAV_STATE_STANDBY,
    };
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: flight_mode.custom_mode(),
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
        base_mode: base,
        system_status: status,
        mavlink_version: 3,
    })
}

/// Whether the commander would take an arm now: calibrated, on the ground, the flight not over.
pub fn armable(l: &Latest) -> bool {
    l.setpoint
        .is_some_and(|s| matches!(s.phase, phase::IDLE | phase::ARMED | phase::SPIN_UP))
}

/// SYS_STATUS: the sensors, their health (the calibration, the estimates' validity, the
/// range and flow quality; the pre-arm check while an arm would be taken, [`armable`]), the
/// battery's filtered voltage (remaining: unknown, -1).
pub fn sys_status(l: &Latest) -> MavMessage {
    use MavSysStatusSensor as S;
    let mut health = S::MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        | S::MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
        | S::MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
        | S::MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL;
    if l.imu.is_some_and(|m| m.cal_state == cal_state::VALID) {
        health |= S::MAV_SYS_STATUS_SENSOR_3D_GYRO | S::MAV_SYS_STATUS_SENSOR_3D_ACCEL;
    }
    if l.height.is_some_and(|h| h.height_valid != 0) {
        health |= S::MAV_SYS_STATUS_SENSOR_LASER_POSITION;
    }
    if l.flow.is_some_and(|f| f.valid != 0) {
        health |= S::MAV_SYS_STATUS_SENSOR_OPTICAL_FLOW;
    }
    if armable(l) {
        health |= S::MAV_SYS_STATUS_PREARM_CHECK;
    }
    let volts = l.setpoint.map_or(0.0, |s| s.battery_v);
    if volts > 0.0 {
        health |= S::MAV_SYS_STATUS_SENSOR_BATTERY;
    }
    MavMessage::SYS_STATUS(SYS_STATUS_DATA {
        onboard_control_sensors_present: sensors(),
        onboard_control_sensors_enabled: sensors(),
        onboard_control_sensors_health: health,
        voltage_battery: if volts > 0.0 {
            (volts * 1e3).round().min(65534.0) as u16
        } else {
            u16::MAX
        },
        current_battery: -1,
        battery_remaining: -1,
        ..Default::default()
    })
}

/// GPS_RAW_INT: no GPS (MAVLink's GPS_FIX_TYPE_NO_GPS; the vehicle flies on flow and range),
/// so a ground station shows the position of GLOBAL_POSITION_INT and waits for no fix.
pub fn gps_raw_int(l: &Latest) -> MavMessage {
    MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA {
        time_usec: l
            .setpoint
            .map_or(0, |s| (s.header.tick as f64 * TICK_S * 1e6) as u64),
        fix_type: GpsFixType::GPS_FIX_TYPE_NO_GPS,
        eph: u16::MAX,
        epv: u16::MAX,
        vel: u16::MAX,
        cog: u16::MAX,
        satellites_visible: u8::MAX,
        ..Default::default()
    })
}

/// MISSION_CURRENT: the item flown (or next to fly) of `total`; `flown`: whether the
/// commander flies the mission (`Some`), and whether it reached every item.
pub fn mission_current(seq: u16, total: u16, flown: Option<bool>) -> MavMessage {
    MavMessage::MISSION_CURRENT(MISSION_CURRENT_DATA {
        seq,
        total,
        mission_state: match flown {
            _ if total == 0 => MissionState::MISSION_STATE_NO_MISSION,
            None => MissionState::MISSION_STATE_NOT_STARTED,
            Some(false) => MissionState::MISSION_STATE_ACTIVE,
            Some(true) => MissionState::MISSION_STATE_COMPLETE,
        },
        ..Default::default()
    })
}

/// EXTENDED_SYS_STATE: on the ground, taking off, in the air or landing.
pub fn extended_sys_state(l: &Latest) -> MavMessage {
    let landed = match l.setpoint.map(|s| s.phase) {
        Some(phase::SPIN_UP | phase::TAKE_OFF) => MavLandedState::MAV_LANDED_STATE_TAKEOFF,
        Some(phase::HOVER) => MavLandedState::MAV_LANDED_STATE_IN_AIR,
        Some(phase::LAND) => MavLandedState::MAV_LANDED_STATE_LANDING,
        Some(_) => MavLandedState::MAV_LANDED_STATE_ON_GROUND,
        None => MavLandedState::MAV_LANDED_STATE_UNDEFINED,
    };
    MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
        vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
        landed_state: landed,
    })
}

/// ATTITUDE: the estimate, roll/pitch/yaw and body rates in MAVLink's frames.
pub fn attitude(a: &AttitudeEst) -> MavMessage {
    let e = ned::euler(a.euler);
    let w = ned::vector(a.rates);
    MavMessage::ATTITUDE(ATTITUDE_DATA {
        time_boot_ms: boot_ms(&a.header),
        roll: e[0] as f32,
        pitch: e[1] as f32,
        yaw: e[2] as f32,
        rollspeed: w[0] as f32,
        pitchspeed: w[1] as f32,
        yawspeed: w[2] as f32,
    })
}

/// The estimated position and velocity, north-east-down from the start point: the
/// dead-reckoned horizontal position, the height, the flow velocity turned by the estimated yaw.
fn ned_state(h: &HeightEst, a: Option<&AttitudeEst>) -> ([f64; 3], [f64; 3]) {
    let yaw = a.map_or(0.0, |a| a.euler[2]);
    let v = ned::yaw_to_world(h.v_body, yaw);
    (
        ned::vector([h.position[0], h.position[1], h.height]),
        ned::vector([v[0], v[1], h.vz]),
    )
}

/// LOCAL_POSITION_NED: the estimate from the start point, north-east-down.
pub fn local_position(h: &HeightEst, a: Option<&AttitudeEst>) -> MavMessage {
    let (p, v) = ned_state(h, a);
    MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
        time_boot_ms: boot_ms(&h.header),
        x: p[0] as f32,
        y: p[1] as f32,
        z: p[2] as f32,
        vx: v[0] as f32,
        vy: v[1] as f32,
        vz: v[2] as f32,
    })
}

/// GLOBAL_POSITION_INT: the estimate on the globe around the configured origin.
pub fn global_position(h: &HeightEst, a: Option<&AttitudeEst>, geo: &ned::Geodetic) -> MavMessage {
    let (p, v) = ned_state(h, a);
    let g = geo.of(p);
    let heading = a.map_or(0.0, |a| ned::euler(a.euler)[2]).to_degrees();
    MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
        time_boot_ms: boot_ms(&h.header),
        lat: (g[0] * 1e7).round() as i32,
        lon: (g[1] * 1e7).round() as i32,
        alt: (g[2] * 1e3).round() as i32,
        relative_alt: (-p[2] * 1e3).round() as i32,
        vx: (v[0] * 100.0).round() as i16,
        vy: (v[1] * 100.0).round() as i16,
        vz: (v[2] * 100.0).round() as i16,
        hdg: ((heading.rem_euclid(360.0) * 100.0).round() as u16) % 36000,
    })
}

/// HOME_POSITION: the start point.
pub fn home_position(geo: &ned::Geodetic) -> MavMessage {
    MavMessage::HOME_POSITION(HOME_POSITION_DATA {
        latitude: (geo.origin[0] * 1e7).round() as i32,
        longitude: (geo.origin[1] * 1e7).round() as i32,
        altitude: (geo.origin[2] * 1e3).round() as i32,
        q: [1.0, 0.0, 0.0, 0.0],
        ..Default::default()
    })
}

/// DISTANCE_SENSOR: the downward range finder's measurement (`range_limits`: the valid span
/// the stack accepts, m).
pub fn distance_sensor(r: &Range, range_limits: [f64; 2]) -> MavMessage {
    let cm = |m: f64| (m * 100.0).round().clamp(0.0, 65535.0) as u16;
    MavMessage::DISTANCE_SENSOR(DISTANCE_SENSOR_DATA {
        time_boot_ms: boot_ms(&r.header),
        min_distance: cm(range_limits[0]),
        max_distance: cm(range_limits[1]),
        current_distance: cm(r.distance_m),
        mavtype: MavDistanceSensor::MAV_DISTANCE_SENSOR_LASER,
        id: 0,
        orientation: MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270,
        covariance: 255,
        ..Default::default()
    })
}

/// OPTICAL_FLOW_RAD: the flow sensor's angular rate integrated over its window, about
/// MAVLink's body axes, with its quality and the estimated height.
pub fn optical_flow(f: &Flow, height: Option<f64>) -> MavMessage {
    let rate = ned::vector([f.flow_rad_s[0], f.flow_rad_s[1], 0.0]);
    MavMessage::OPTICAL_FLOW_RAD(OPTICAL_FLOW_RAD_DATA {
        time_usec: (f.header.tick as f64 * TICK_S * 1e6) as u64,
        integration_time_us: (f.window_s * 1e6) as u32,
        integrated_x: (rate[0] * f.window_s) as f32,
        integrated_y: (rate[1] * f.window_s) as f32,
        distance: height.map_or(-1.0, |h| h as f32),
        temperature: 0,
        sensor_id: 0,
        quality: if f.valid != 0 {
            f.squal.min(255) as u8
        } else {
            0
        },
        ..Default::default()
    })
}

/// AUTOPILOT_VERSION: what the link can do (MAVLink 2, parameters as C-cast floats,
/// local position targets, COMMAND_INT, the mission protocol with MISSION_ITEM_INT).
pub fn autopilot_version(uid: u64) -> MavMessage {
    use MavProtocolCapability as C;
    let v = env!("CARGO_PKG_VERSION")
        .split('.')
        .map(|x| x.parse::<u32>().unwrap_or(0))
        .chain(std::iter::repeat(0))
        .take(3)
        .collect::<Vec<_>>();
    MavMessage::AUTOPILOT_VERSION(AUTOPILOT_VERSION_DATA {
        capabilities: C::MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | C::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
            | C::MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | C::MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | C::MAV_PROTOCOL_CAPABILITY_MISSION_INT,
        uid,
        // major.minor.patch, release (0xff) in the low byte
        flight_sw_version: v[0] << 24 | v[1] << 16 | v[2] << 8 | 0xff,
        ..Default::default()
    })
}

/// PROTOCOL_VERSION: MAVLink 2 (version 200, from 100). Deprecated in the common dialect, but
/// ground stations (QGroundControl among them) still ask for it before they speak MAVLink 2.
#[allow(deprecated)]
pub fn protocol_version() -> MavMessage {
    MavMessage::PROTOCOL_VERSION(PROTOCOL_VERSION_DATA {
        version: 200,
        min_version: 100,
        max_version: 200,
        ..Default::default()
    })
}

/// STATUSTEXT: a line for the ground station's log, in chunks of 50 characters when it is
/// longer (`id`, non-zero, ties them together; MAVLink's chunked STATUSTEXT).
pub fn status_text(severity: MavSeverity, text: &str, id: u16) -> Vec<MavMessage> {
    let mut chunks: Vec<String> = Vec::new();
    let mut cur = String::new();
    for ch in text.chars() {
        if cur.len() + ch.len_utf8() > 50 {
            chunks.push(std::mem::take(&mut cur));
        }
        cur.push(ch);
    }
    chunks.push(cur);
    let one = chunks.len() == 1;
    chunks
        .iter()
        .enumerate()
        .map(|(i, t)| {
            MavMessage::STATUSTEXT(STATUSTEXT_DATA {
                severity,
                text: t.as_str().into(),
                id: if one { 0 } else { id },
                chunk_seq: i as u8,
            })
        })
        .collect()
}
