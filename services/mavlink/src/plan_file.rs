//! A QGroundControl plan (`.plan`, JSON: `mission.items` and `mission.plannedHomePosition`)
//! as the commander's waypoints, for `flightctl cmd mission FILE.plan`. The planned home
//! position is the start point; each simple item becomes the mission item a ground station
//! would upload, read by [`super::mission::plan`] (the same kinds and frames as the mission
//! protocol). Survey and other complex items, and a landing (`cmd mission` holds at the last
//! waypoint; `flightctl cmd land` lands), are refused with the item named.

use super::mission;
use super::ned::Geodetic;
use ::mavlink::dialects::common::*;
use anyhow::{anyhow, bail, Context, Result};
use serde::Deserialize;
use std::path::Path;

#[derive(Deserialize)]
#[serde(rename_all = "camelCase")]
struct PlanFile {
    file_type: String,
    mission: Mission,
}

#[derive(Deserialize)]
#[serde(rename_all = "camelCase")]
struct Mission {
    items: Vec<Item>,
    planned_home_position: [f64; 3],
}

#[derive(Deserialize)]
#[serde(rename_all = "camelCase")]
struct Item {
    #[serde(rename = "type")]
    kind: String,
    #[serde(default)]
    command: Option<u16>,
    #[serde(default)]
    frame: Option<u8>,
    /// Seven numbers; QGroundControl writes null for NaN.
    #[serde(default)]
    params: Vec<Option<f64>>,
}

/// The waypoints ([x, y, height, yaw deg, hold s]) of the plan at `path`, at most `max`.
pub fn load(path: &Path, max: usize) -> Result<Vec<[f64; 5]>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let f: PlanFile = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a QGroundControl plan", path.display()))?;
    waypoints(&f, max).with_context(|| format!("{}", path.display()))
}

fn waypoints(f: &PlanFile, max: usize) -> Result<Vec<[f64; 5]>> {
    if f.file_type != "Plan" {
        bail!("fileType `{}`, not `Plan`", f.file_type);
    }
    let mut items = Vec::new();
    for (i, it) in f.mission.items.iter().enumerate() {
        if it.kind != "SimpleItem" {
            bail!(
                "mission item {i}: a {} (only simple items are flown)",
                it.kind
            );
        }
        let command = it
            .command
            .ok_or_else(|| anyhow!("mission item {i}: no command"))?;
        let command = match command {
            16 => MavCmd::MAV_CMD_NAV_WAYPOINT,
            19 => MavCmd::MAV_CMD_NAV_LOITER_TIME,
            22 => MavCmd::MAV_CMD_NAV_TAKEOFF,
            93 => MavCmd::MAV_CMD_NAV_DELAY,
            21 => bail!(
                "mission item {i}: a landing (`flightctl cmd mission` holds at the last waypoint; land with `flightctl cmd land`)"
            ),
            n => bail!(
                "mission item {i}: command {n} not flown (16 NAV_WAYPOINT, 19 NAV_LOITER_TIME, 22 NAV_TAKEOFF, 93 NAV_DELAY)"
            ),
        };
        #[allow(deprecated)]
        let frame = match it.frame {
            Some(0) => MavFrame::MAV_FRAME_GLOBAL,
            Some(1) => MavFrame::MAV_FRAME_LOCAL_NED,
            Some(2) => MavFrame::MAV_FRAME_MISSION,
            Some(3) => MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT,
            Some(5) => MavFrame::MAV_FRAME_GLOBAL_INT,
            Some(6) => MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            f => bail!("mission item {i}: frame {f:?} not flown (0, 1, 2, 3, 5, 6)"),
        };
        if it.params.len() != 7 {
            bail!("mission item {i}: {} params, not 7", it.params.len());
        }
        let p = |k: usize| it.params[k].map_or(f32::NAN, |x| x as f32);
        let deg = |k: usize| it.params[k].map_or(0, |x| (x * 1e7).round() as i32);
        items.push(MISSION_ITEM_INT_DATA {
            seq: i as u16,
            frame,
            command,
            autocontinue: 1,
            param1: p(0),
            param2: p(1),
            param3: p(2),
            param4: p(3),
            x: deg(4),
            y: deg(5),
            z: p(6),
            ..Default::default()
        });
    }
    if items.is_empty() {
        bail!("no mission items");
    }
    let geo = Geodetic {
        origin: f.mission.planned_home_position,
    };
    let plan = mission::plan(&items, 0, &geo, [0.0; 3], 0.0, max, |_| true)
        .map_err(|(r, why)| anyhow!("{why} ({r:?})"))?;
    Ok(plan.waypoints)
}

#[cfg(test)]
mod tests {
    use super::*;

    const PLAN: &str = r#"{
        "fileType": "Plan", "version": 1, "groundStation": "QGroundControl",
        "geoFence": {"circles": [], "polygons": [], "version": 2},
        "rallyPoints": {"points": [], "version": 2},
        "mission": {
            "version": 2, "firmwareType": 12, "vehicleType": 2, "cruiseSpeed": 15, "hoverSpeed": 5,
            "plannedHomePosition": [47.397742, 8.545594, 488.0],
            "items": [
                {"type": "SimpleItem", "autoContinue": true, "command": 22, "doJumpId": 1,
                 "frame": 3, "params": [0, 0, 0, null, 47.397742, 8.545594, 0.8]},
                {"type": "SimpleItem", "autoContinue": true, "command": 16, "doJumpId": 2,
                 "frame": 3, "params": [1.5, 0, 0, null, 47.3977465, 8.545594, 0.8]},
                {"type": "SimpleItem", "autoContinue": true, "command": 16, "doJumpId": 3,
                 "frame": 3, "params": [0, 0, 0, 90, 47.3977465, 8.5455874, 1.0]}
            ]
        }
    }"#;

    #[test]
    fn a_qgroundcontrol_plan_is_the_commanders_waypoints() {
        let f: PlanFile = serde_json::from_str(PLAN).unwrap();
        let w = waypoints(&f, 16).unwrap();
        assert_eq!(w.len(), 3);
        // the take-off over the home position, 0.8 m up
        assert!(w[0][0].abs() < 1e-6 && w[0][1].abs() < 1e-6 && (w[0][2] - 0.8).abs() < 1e-6);
        // 4.5e-6 degree north is 0.5 m; its hold 1.5 s
        assert!((w[1][0] - 0.5).abs() < 0.01, "{w:?}");
        assert_eq!(w[1][4], 1.5);
        // 6.6e-6 degree west is 0.5 m to the left (+y); heading 90 deg east is -90 deg
        assert!((w[2][1] - 0.5).abs() < 0.01, "{w:?}");
        assert!((w[2][3] + 90.0).abs() < 1e-9, "{w:?}");
        // a refused item is named by its index in the plan
        for (at, command, why) in [(2, 21, "landing"), (1, 20, "not flown")] {
            let mut plan: PlanFile = serde_json::from_str(PLAN).unwrap();
            plan.mission.items[at].command = Some(command);
            let e = format!("{:#}", waypoints(&plan, 16).unwrap_err());
            assert!(
                e.contains(&format!("mission item {at}:")) && e.contains(why),
                "{e}"
            );
        }
    }
}
