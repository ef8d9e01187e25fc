//! Commands from outside the pipeline (`flightctl cmd`, a mission, a ground station) and the
//! commander's answers. The supervisor is the one writer of [`Command`]s: a client asks it over
//! the control service, it stamps an id and the tick the command applies from, and the
//! controller's commander accepts or rejects it on that tick, answering with a [`CommandAck`]
//! of the same id. What the commander does with an accepted command is in its
//! [`crate::Setpoint`] from then on, so a restarted or swapped-in controller carries it on.

use crate::*;

/// What a [`Command`] asks for ([`Command::kind`]).
pub mod command_kind {
    /// Spin the motors up on the ground (after calibration).
    pub const ARM: u64 = 1;
    /// Stop the motors (on the ground only).
    pub const DISARM: u64 = 2;
    /// Take off to `target[2]` m (arms first if needed).
    pub const TAKEOFF: u64 = 3;
    /// Land where the vehicle is.
    pub const LAND: u64 = 4;
    /// Hold the position and height where the vehicle is.
    pub const HOLD: u64 = 5;
    /// Fly to `target` (x, y, height; the start point's frame) under `speed`, face `yaw` if
    /// `yaw_set`, and hold there.
    pub const GOTO: u64 = 6;
    /// Fly at `velocity` (world, or body-yaw frame if `frame` is [`super::frame::BODY`]) for
    /// `duration_s`, then hold.
    pub const VELOCITY: u64 = 7;
    /// Fly the `count` waypoints in order, holding `hold_s` at each, then hold at the last.
    pub const MISSION: u64 = 8;
    pub const NAMES: [&str; 9] = [
        "none", "arm", "disarm", "takeoff", "land", "hold", "goto", "velocity", "mission",
    ];
}

/// Frames of [`Command::velocity`].
pub mod frame {
    /// x, y of the start point's frame (the dead-reckoned position's), z up.
    pub const WORLD: u64 = 0;
    /// x forward, y left of the vehicle's heading, z up.
    pub const BODY: u64 = 1;
}

/// The most waypoints a mission holds (the commander keeps them in its setpoint).
pub const MAX_WAYPOINTS: usize = 16;

schema_struct! {
/// A command to the commander. `header.tick`: the newest tick the supervisor saw when it sent
/// it.
#[repr(C)]
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("quad.Command.v1")]
pub struct Command {
    pub header: Header,
    /// Numbered by the supervisor from 1; its ack carries it back.
    pub id: u64,
    /// One of [`command_kind`].
    pub kind: u64,
    /// The first tick on which it may apply (the commander applies it on the first step at or
    /// after it); in lockstep the supervisor gives one ahead of the pipeline, so that a run
    /// with the same commands is the same run.
    pub apply_tick: u64,
    /// Goto: x, y, height, m; takeoff: the height in `target[2]`.
    pub target: [f64; 3],
    /// Goto: the heading to face, rad, if `yaw_set`.
    pub yaw: f64,
    pub yaw_set: u64,
    /// Goto, mission: the speed limit, m/s (0: the configured one).
    pub speed: f64,
    /// Velocity: m/s in `frame`, for `duration_s`.
    pub velocity: [f64; 3],
    pub frame: u64,
    pub duration_s: f64,
    /// Mission: the waypoints (x, y, height m, yaw rad, hold s), the first `count` of each.
    pub count: u64,
    pub wp_x: [f64; MAX_WAYPOINTS],
    pub wp_y: [f64; MAX_WAYPOINTS],
    pub wp_z: [f64; MAX_WAYPOINTS],
    pub wp_yaw: [f64; MAX_WAYPOINTS],
    pub wp_hold: [f64; MAX_WAYPOINTS],
}
}
message!(Command, COMMAND, [target: 1.0e3, yaw: 1.0e3, speed: 1.0e3, velocity: 1.0e3, duration_s: 1.0e6, wp_x as "waypoints": 1.0e6, wp_y as "waypoints": 1.0e6, wp_z as "waypoints": 1.0e6, wp_yaw as "waypoints": 1.0e6, wp_hold as "waypoints": 1.0e6]);

/// Why the commander refused a command ([`CommandAck::reason`]).
pub mod reject {
    pub const NONE: u64 = 0;
    /// Not one of [`super::command_kind`].
    pub const UNKNOWN: u64 = 1;
    /// Before the gyro calibration is done.
    pub const NOT_CALIBRATED: u64 = 2;
    /// A target (or waypoint) outside the flight area (`commander.fence_*`).
    pub const OUTSIDE_FENCE: u64 = 3;
    /// A flight command (hold, goto, velocity, mission, land) on the ground.
    pub const NOT_FLYING: u64 = 4;
    /// Disarm or take-off while flying.
    pub const FLYING: u64 = 5;
    /// While the commander lands by itself (low battery, lost flow).
    pub const LANDING: u64 = 6;
    /// A value out of its range (speed, duration, height, waypoint count).
    pub const BAD_VALUE: u64 = 7;
    /// After the landing: the flight is over.
    pub const DONE: u64 = 8;
    pub const NAMES: [&str; 9] = [
        "",
        "unknown command",
        "the calibration is not done",
        "outside the flight area",
        "not flying",
        "flying",
        "landing by itself",
        "a value out of range",
        "the flight is over",
    ];
}

schema_struct! {
/// The commander's answer to the command `id`, on the tick it applied it.
#[repr(C)]
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("quad.CommandAck.v1")]
pub struct CommandAck {
    pub header: Header,
    pub id: u64,
    pub kind: u64,
    /// 1: accepted; 0: refused for `reason` (one of [`reject`]).
    pub accepted: u64,
    pub reason: u64,
    /// The tick the command asked to apply from (the ack's own is the one it applied on).
    pub apply_tick: u64,
}
}
message!(CommandAck, COMMAND_ACK, []);

impl CommandAck {
    /// The answer in words: `accepted` or `refused: <reason>`.
    pub fn text(&self) -> String {
        if self.accepted == 1 {
            "accepted".into()
        } else {
            let why = reject::NAMES
                .get(self.reason as usize)
                .copied()
                .unwrap_or("unknown reason");
            format!("refused: {why}")
        }
    }
}
