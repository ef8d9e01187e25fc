//! Scheduled sensor faults: windows in which a sensor goes silent.
//!
//! A silent sensor publishes no measurement. In lockstep a consumer waits for every sample that
//! is due, so the sample still goes out, marked as carrying nothing (range status `NO_DATA`,
//! flow `valid = 0` with quality 0, battery status `NO_DATA`); consumers treat it as absent,
//! and the age of their newest real measurement grows as it would in silence. The IMU is the
//! pipeline's clock and cannot be silenced.

use serde::{Deserialize, Serialize};

/// A sensor that can go silent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Sensor {
    Range,
    Flow,
    Battery,
}

/// One silent window.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Silence {
    pub sensor: Sensor,
    /// Start, s of sim time.
    pub from_s: f64,
    /// Length, s.
    pub for_s: f64,
}

/// The `[faults]` section of a truth profile. Absent: no scheduled fault.
#[derive(Debug, Clone, Default, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct FaultsProfile {
    #[serde(default)]
    pub silent: Vec<Silence>,
}

impl FaultsProfile {
    /// Is `sensor` silent at `tick`? A window covers the ticks from `from_s` (rounded to the
    /// tick) for `for_s` (rounded to whole ticks).
    pub fn silent(&self, sensor: Sensor, tick: u64) -> bool {
        let t = |s: f64| (s / ipc_types::TICK_S).round() as u64;
        self.silent.iter().any(|w| {
            let from = t(w.from_s);
            w.sensor == sensor && tick >= from && tick < from + t(w.for_s)
        })
    }

    pub fn check(&self) -> Result<(), String> {
        for (i, w) in self.silent.iter().enumerate() {
            if !(w.from_s.is_finite() && w.from_s >= 0.0 && w.for_s.is_finite() && w.for_s > 0.0) {
                return Err(format!(
                    "key `faults.silent[{i}]`: from_s must be ≥ 0 and for_s > 0, got {} and {}",
                    w.from_s, w.for_s
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_window_silences_only_its_sensor_and_only_inside() {
        let f = FaultsProfile {
            silent: vec![Silence {
                sensor: Sensor::Flow,
                from_s: 10.0,
                for_s: 2.0,
            }],
        };
        assert!(!f.silent(Sensor::Flow, 4999));
        assert!(f.silent(Sensor::Flow, 5000) && f.silent(Sensor::Flow, 5999));
        assert!(!f.silent(Sensor::Flow, 6000));
        assert!(!f.silent(Sensor::Range, 5500));
        let bad = FaultsProfile {
            silent: vec![Silence {
                sensor: Sensor::Range,
                from_s: 1.0,
                for_s: -1.0,
            }],
        };
        assert!(bad.check().unwrap_err().contains("faults.silent[0]"));
    }
}
