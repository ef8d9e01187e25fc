//! The MAVLink ground-station link's settings (gains.toml `[mavlink]`, used by `flightctl run
//! --mavlink URL`): who the vehicle is on the link, where its start point is on the globe, how
//! often it reports, and how it treats a stream of setpoints that stops.

use serde::{Deserialize, Serialize};

/// gains.toml `[mavlink]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MavlinkLink {
    /// The vehicle's MAVLink system id (1–255; its component id is 1, the autopilot).
    pub system_id: u32,
    /// The start point on the globe: latitude and longitude in degrees, altitude above mean sea
    /// level in m (GLOBAL_POSITION_INT, HOME_POSITION, NAV_TAKEOFF's altitude).
    pub origin: [f64; 3],
    /// Rate of ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT, DISTANCE_SENSOR and
    /// OPTICAL_FLOW_RAD, Hz (HEARTBEAT and SYS_STATUS go at 1 Hz).
    pub telemetry_hz: f64,
    /// A stream of SET_POSITION_TARGET_LOCAL_NED that stops for this long ends in a hold, s.
    pub setpoint_timeout_s: f64,
}

impl MavlinkLink {
    pub fn check(&self) -> anyhow::Result<()> {
        if !(1..=255).contains(&self.system_id) {
            anyhow::bail!(
                "key `gains.mavlink.system_id` must be 1 to 255, got {}",
                self.system_id
            );
        }
        let [lat, lon, alt] = self.origin;
        if !(lat.abs() <= 89.0 && lon.abs() <= 180.0 && alt.is_finite()) {
            anyhow::bail!(
                "key `gains.mavlink.origin` must be [latitude within ±89°, longitude within ±180°, altitude m], got {:?}",
                self.origin
            );
        }
        if !(self.telemetry_hz.is_finite() && (0.1..=100.0).contains(&self.telemetry_hz)) {
            anyhow::bail!(
                "key `gains.mavlink.telemetry_hz` must be 0.1 to 100, got {}",
                self.telemetry_hz
            );
        }
        if !(self.setpoint_timeout_s.is_finite() && self.setpoint_timeout_s > 0.0) {
            anyhow::bail!(
                "key `gains.mavlink.setpoint_timeout_s` must be a positive number, got {}",
                self.setpoint_timeout_s
            );
        }
        Ok(())
    }
}
