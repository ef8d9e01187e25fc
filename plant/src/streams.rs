//! The plant's random streams. Every random process has a ChaCha stream of its own under the
//! run's seed, so that turning one on or off leaves the numbers every other one draws unchanged
//! (stream 0 is the sensors' and rotors' noise, drawn in a fixed order every tick).

/// Turbulence and gusts.
pub const AIR: u64 = 1;
/// The vehicle's unit-to-unit spread (drawn once).
pub const SPREAD: u64 = 2;
/// Optical-flow dropouts and outliers.
pub const FLOW_FAULTS: u64 = 3;
/// Range outliers.
pub const RANGE_FAULTS: u64 = 4;
/// The battery voltage sensor's noise.
pub const BATTERY_SENSOR: u64 = 5;
