//! The commander's settings (gains.toml `[commander]`: the flight area, speeds, when a waypoint
//! counts as reached) and mission files (`flightctl run --mission FILE`, `flightctl cmd
//! mission FILE`): a list of waypoints in the start point's frame.

use serde::{Deserialize, Serialize};
use std::path::Path;

/// gains.toml `[commander]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Commander {
    /// The flight area, (x, y, height) m in the start point's frame: a target outside it is
    /// refused.
    pub fence_min: [f64; 3],
    pub fence_max: [f64; 3],
    /// The speed of a go-to or a mission without its own, m/s.
    pub speed: f64,
    /// The largest speed a command may ask for, m/s.
    pub max_speed: f64,
    /// How fast the setpoint speeds up and slows down, m/s².
    pub accel: f64,
    /// A waypoint is reached once the estimated position is this close, m.
    pub reach_m: f64,
    /// The longest velocity command, s.
    pub max_duration_s: f64,
    /// Lockstep: a command applies this far ahead of the pipeline's newest tick when the
    /// supervisor sends it, s (so that it reaches the controller before its tick).
    pub lead_s: f64,
}

impl Commander {
    /// Whether (x, y, height) lies inside the flight area.
    pub fn inside(&self, p: [f64; 3]) -> bool {
        (0..3).all(|i| p[i] >= self.fence_min[i] && p[i] <= self.fence_max[i])
    }

    pub fn check(&self) -> anyhow::Result<()> {
        for (k, x) in [
            ("gains.commander.speed", self.speed),
            ("gains.commander.max_speed", self.max_speed),
            ("gains.commander.accel", self.accel),
            ("gains.commander.reach_m", self.reach_m),
            ("gains.commander.max_duration_s", self.max_duration_s),
        ] {
            if !(x.is_finite() && x > 0.0) {
                anyhow::bail!("key `{k}` must be a positive number, got {x}");
            }
        }
        if !(self.lead_s.is_finite() && self.lead_s >= 0.0) {
            anyhow::bail!(
                "key `gains.commander.lead_s` must be a number ≥ 0, got {}",
                self.lead_s
            );
        }
        if self.speed > self.max_speed {
            anyhow::bail!("key `gains.commander.speed` must not exceed `max_speed`");
        }
        if (0..3).any(|i| !(self.fence_min[i].is_finite() && self.fence_min[i] < self.fence_max[i]))
            || self.fence_max.iter().any(|x| !x.is_finite())
        {
            anyhow::bail!("keys `gains.commander.fence_min` < `fence_max` on every axis, finite");
        }
        Ok(())
    }
}

/// One waypoint of a mission file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Waypoint {
    pub x: f64,
    pub y: f64,
    pub height: f64,
    /// The heading to face there, degrees from the start heading.
    #[serde(default)]
    pub yaw_deg: f64,
    /// Time to hold there once reached, s.
    #[serde(default = "default_hold")]
    pub hold_s: f64,
}

fn default_hold() -> f64 {
    2.0
}

/// A mission file: the waypoints, flown in order after the take-off; the vehicle lands after
/// the last one's hold (`run --mission`) or holds there (`cmd mission`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MissionFile {
    /// The take-off height, m (default: the gains' `mission.takeoff_height`).
    pub takeoff_height: Option<f64>,
    /// The speed between waypoints, m/s (default: `commander.speed`).
    pub speed: Option<f64>,
    #[serde(rename = "waypoint")]
    pub waypoints: Vec<Waypoint>,
}

impl MissionFile {
    /// Reads and checks a mission file: at least one waypoint, at most `max`, every value
    /// finite, holds ≥ 0; errors name the file and the waypoint.
    pub fn load(path: &Path, max: usize) -> anyhow::Result<MissionFile> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| anyhow::anyhow!("cannot read mission {}: {e}", path.display()))?;
        let m: MissionFile = toml::from_str(&text)
            .map_err(|e| anyhow::anyhow!("mission {}: {}", path.display(), e.message()))?;
        m.check(max)
            .map_err(|e| anyhow::anyhow!("mission {}: {e}", path.display()))?;
        Ok(m)
    }

    pub fn check(&self, max: usize) -> anyhow::Result<()> {
        if self.waypoints.is_empty() || self.waypoints.len() > max {
            anyhow::bail!(
                "a mission holds 1 to {max} waypoints, this one {}",
                self.waypoints.len()
            );
        }
        for (i, w) in self.waypoints.iter().enumerate() {
            let vals = [w.x, w.y, w.height, w.yaw_deg, w.hold_s];
            if vals.iter().any(|v| !v.is_finite()) || w.hold_s < 0.0 || w.height <= 0.0 {
                anyhow::bail!(
                    "waypoint {}: x, y, height, yaw_deg, hold_s must be finite, height > 0, hold_s ≥ 0",
                    i + 1
                );
            }
        }
        for (k, v) in [
            ("takeoff_height", self.takeoff_height),
            ("speed", self.speed),
        ] {
            if v.is_some_and(|v| !(v.is_finite() && v > 0.0)) {
                anyhow::bail!("`{k}` must be a positive number");
            }
        }
        Ok(())
    }

    /// The configuration overrides (`--set`) that fly it as the configured mission: its
    /// waypoints, and its take-off height and speed where it gives them.
    pub fn overrides(&self) -> Vec<String> {
        let rows: Vec<String> = self
            .rows()
            .iter()
            .map(|r| format!("[{}]", r.map(|v| format!("{v:?}")).join(", ")))
            .collect();
        let mut sets = vec![format!("mission.waypoints=[{}]", rows.join(", "))];
        if let Some(h) = self.takeoff_height {
            sets.push(format!("mission.takeoff_height={h:?}"));
        }
        if let Some(s) = self.speed {
            sets.push(format!("commander.speed={s:?}"));
        }
        sets
    }

    /// The waypoints as the gains' `mission.waypoints` rows: [x, y, height, yaw deg, hold s].
    pub fn rows(&self) -> Vec<[f64; 5]> {
        self.waypoints
            .iter()
            .map(|w| [w.x, w.y, w.height, w.yaw_deg, w.hold_s])
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_example_mission_loads_and_bad_ones_are_named() {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config");
        let m = MissionFile::load(&Path::new(dir).join("square.toml"), 16).unwrap();
        assert_eq!(m.waypoints.len(), 4);
        let tmp = std::env::temp_dir().join(format!("mission-{}.toml", std::process::id()));
        for (text, want) in [
            ("[[waypoint]]\nx = 0\ny = 0\n", "missing field `height`"),
            ("waypoint = []\n", "1 to 16 waypoints"),
            ("[[waypoint]]\nx = 0\ny = 0\nheight = -1\n", "waypoint 1"),
            (
                "[[waypoint]]\nx = 0\ny = 0\nheight = 1\nspeed = 2\n",
                "unknown field `speed`",
            ),
        ] {
            std::fs::write(&tmp, text).unwrap();
            let e = format!("{:#}", MissionFile::load(&tmp, 16).unwrap_err());
            assert!(e.contains(want) && e.contains("mission"), "{e}");
        }
        std::fs::remove_file(&tmp).ok();
    }
}
