//! What a ground station asks for, in the stack's terms: COMMAND_LONG and
//! SET_POSITION_TARGET_LOCAL_NED become the commander's commands ([`CommandText`], in the
//! stack's frame through [`super::ned`]), requests for a message become that message. Pure.

use super::ned;
use crate::command::CommandText;
use ::mavlink::dialects::common::*;

/// What to do with a COMMAND_LONG.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// Give the commander this command; answer with its verdict.
    Command(CommandText),
    /// Send this message (by its id) and answer ACCEPTED.
    Send(u32),
    /// Answer at once with this result (an unknown or malformed command).
    Refuse(MavResult, &'static str),
}

/// The messages a ground station may ask for with MAV_CMD_REQUEST_MESSAGE.
pub const REQUESTABLE: &[u32] = &[
    0,   // HEARTBEAT
    1,   // SYS_STATUS
    30,  // ATTITUDE
    32,  // LOCAL_POSITION_NED
    33,  // GLOBAL_POSITION_INT
    148, // AUTOPILOT_VERSION
    242, // HOME_POSITION
    245, // EXTENDED_SYS_STATE
    300, // PROTOCOL_VERSION
];

/// The action of a COMMAND_LONG (the deprecated requests of a message too: ground stations
/// still send them). `origin_alt`: the start point's altitude (NAV_TAKEOFF's
/// param7 is an altitude above mean sea level; NaN takes off to the configured height).
#[allow(deprecated)]
pub fn of_command_long(c: &COMMAND_LONG_DATA, origin_alt: f64, default_height: f64) -> Action {
    use MavCmd::*;
    let p = |x: f32| x as f64;
    match c.command {
        MAV_CMD_COMPONENT_ARM_DISARM => match c.param1 {
            x if x == 1.0 => Action::Command(CommandText::of("arm")),
            x if x == 0.0 => Action::Command(CommandText::of("disarm")),
            _ => Action::Refuse(MavResult::MAV_RESULT_DENIED, "param1 must be 0 or 1"),
        },
        MAV_CMD_NAV_TAKEOFF => {
            let height = if c.param7.is_nan() {
                default_height
            } else {
                p(c.param7) - origin_alt
            };
            Action::Command(CommandText {
                target: Some([0.0, 0.0, height]),
                ..CommandText::of("takeoff")
            })
        }
        MAV_CMD_NAV_LAND => Action::Command(CommandText::of("land")),
        MAV_CMD_NAV_LOITER_UNLIM => Action::Command(CommandText::of("hold")),
        MAV_CMD_REQUEST_MESSAGE => {
            let id = c.param1;
            if id >= 0.0 && id.fract() == 0.0 && REQUESTABLE.contains(&(id as u32)) {
                Action::Send(id as u32)
            } else {
                Action::Refuse(MavResult::MAV_RESULT_DENIED, "message not available")
            }
        }
        MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES => Action::Send(148),
        MAV_CMD_REQUEST_PROTOCOL_VERSION => Action::Send(300),
        _ => Action::Refuse(MavResult::MAV_RESULT_UNSUPPORTED, "unsupported command"),
    }
}

/// A setpoint of the stream: a position (go-to) or a velocity, in the stack's terms.
#[derive(Debug, Clone, PartialEq)]
pub enum Target {
    Position {
        target: [f64; 3],
        yaw_deg: Option<f64>,
    },
    Velocity {
        velocity: [f64; 3],
        body: bool,
    },
}

impl Target {
    /// The command that flies it; a velocity lasts `duration_s` (renewed while the stream
    /// goes on).
    pub fn command(&self, duration_s: f64) -> CommandText {
        match self {
            Target::Position { target, yaw_deg } => CommandText {
                target: Some(*target),
                yaw_deg: *yaw_deg,
                ..CommandText::of("goto")
            },
            Target::Velocity { velocity, body } => CommandText {
                velocity: Some(*velocity),
                duration_s: Some(duration_s),
                frame: Some(if *body { "body" } else { "world" }.into()),
                ..CommandText::of("velocity")
            },
        }
    }

    /// Whether flying `other` instead changes anything (a repeated go-to is not re-sent).
    pub fn same_as(&self, other: &Target) -> bool {
        let close = |a: &[f64; 3], b: &[f64; 3]| (0..3).all(|i| (a[i] - b[i]).abs() < 1e-3);
        match (self, other) {
            (
                Target::Position {
                    target: a,
                    yaw_deg: ya,
                },
                Target::Position {
                    target: b,
                    yaw_deg: yb,
                },
            ) => {
                close(a, b)
                    && match (ya, yb) {
                        (Some(x), Some(y)) => (x - y).abs() < 0.1,
                        (None, None) => true,
                        _ => false,
                    }
            }
            (
                Target::Velocity {
                    velocity: a,
                    body: ba,
                },
                Target::Velocity {
                    velocity: b,
                    body: bb,
                },
            ) => ba == bb && close(a, b),
            _ => false,
        }
    }
}

/// The target of a SET_POSITION_TARGET_LOCAL_NED, or why it is none: positions in
/// MAV_FRAME_LOCAL_NED (from the start point), velocities there or in a body frame; the
/// acceleration and yaw-rate fields are not flown.
#[allow(deprecated)] // MAV_FRAME_BODY_NED: still sent for body velocities
pub fn of_position_target(m: &SET_POSITION_TARGET_LOCAL_NED_DATA) -> Result<Target, &'static str> {
    use PositionTargetTypemask as T;
    let mask = m.type_mask;
    let uses = |bits: T| !mask.intersects(bits);
    let pos = T::POSITION_TARGET_TYPEMASK_X_IGNORE
        | T::POSITION_TARGET_TYPEMASK_Y_IGNORE
        | T::POSITION_TARGET_TYPEMASK_Z_IGNORE;
    let vel = T::POSITION_TARGET_TYPEMASK_VX_IGNORE
        | T::POSITION_TARGET_TYPEMASK_VY_IGNORE
        | T::POSITION_TARGET_TYPEMASK_VZ_IGNORE;
    let f = |x: f32| x as f64;
    let body = match m.coordinate_frame {
        MavFrame::MAV_FRAME_LOCAL_NED => false,
        MavFrame::MAV_FRAME_BODY_NED | MavFrame::MAV_FRAME_BODY_FRD => true,
        _ => return Err("frame not supported (LOCAL_NED, BODY_NED, BODY_FRD)"),
    };
    if uses(pos) {
        if body {
            return Err("a position target must be in LOCAL_NED");
        }
        let v = [f(m.x), f(m.y), f(m.z)];
        if v.iter().any(|x| !x.is_finite()) {
            return Err("position not finite");
        }
        let yaw_deg = if uses(T::POSITION_TARGET_TYPEMASK_YAW_IGNORE) && m.yaw.is_finite() {
            Some(ned::wrap(-f(m.yaw)).to_degrees())
        } else {
            None
        };
        return Ok(Target::Position {
            target: ned::vector(v),
            yaw_deg,
        });
    }
    if uses(vel) {
        let v = [f(m.vx), f(m.vy), f(m.vz)];
        if v.iter().any(|x| !x.is_finite()) {
            return Err("velocity not finite");
        }
        return Ok(Target::Velocity {
            velocity: ned::vector(v),
            body,
        });
    }
    Err("neither a position nor a velocity (type_mask ignores both)")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn long(command: MavCmd, p1: f32, p7: f32) -> COMMAND_LONG_DATA {
        COMMAND_LONG_DATA {
            command,
            param1: p1,
            param7: p7,
            ..Default::default()
        }
    }

    #[test]
    fn command_longs_map_to_commands() {
        use MavCmd::*;
        let a = |c| of_command_long(&c, 488.0, 0.5);
        assert_eq!(
            a(long(MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0)),
            Action::Command(CommandText::of("arm"))
        );
        assert!(matches!(
            a(long(MAV_CMD_COMPONENT_ARM_DISARM, 0.5, 0.0)),
            Action::Refuse(MavResult::MAV_RESULT_DENIED, _)
        ));
        match a(long(MAV_CMD_NAV_TAKEOFF, 0.0, 488.8)) {
            Action::Command(t) => assert!((t.target.unwrap()[2] - 0.8).abs() < 1e-4),
            other => panic!("{other:?}"),
        }
        match a(long(MAV_CMD_NAV_TAKEOFF, 0.0, f32::NAN)) {
            Action::Command(t) => assert_eq!(t.target.unwrap()[2], 0.5),
            other => panic!("{other:?}"),
        }
        assert_eq!(
            a(long(MAV_CMD_REQUEST_MESSAGE, 148.0, 0.0)),
            Action::Send(148)
        );
        assert!(matches!(
            a(long(MAV_CMD_REQUEST_MESSAGE, 9999.0, 0.0)),
            Action::Refuse(..)
        ));
        assert!(matches!(
            a(long(MAV_CMD_DO_FLIGHTTERMINATION, 1.0, 0.0)),
            Action::Refuse(MavResult::MAV_RESULT_UNSUPPORTED, _)
        ));
    }

    #[test]
    fn position_targets_come_into_the_stack_frame() {
        use PositionTargetTypemask as T;
        let mut m = SET_POSITION_TARGET_LOCAL_NED_DATA {
            x: 0.5,
            y: 0.3,
            z: -0.8,
            yaw: 0.5,
            coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
            type_mask: T::POSITION_TARGET_TYPEMASK_VX_IGNORE
                | T::POSITION_TARGET_TYPEMASK_VY_IGNORE
                | T::POSITION_TARGET_TYPEMASK_VZ_IGNORE
                | T::POSITION_TARGET_TYPEMASK_AX_IGNORE
                | T::POSITION_TARGET_TYPEMASK_AY_IGNORE
                | T::POSITION_TARGET_TYPEMASK_AZ_IGNORE
                | T::POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE,
            ..Default::default()
        };
        match of_position_target(&m).unwrap() {
            Target::Position { target, yaw_deg } => {
                // 0.5 m north, 0.3 m east (right of the start heading), 0.8 m up
                assert!((target[0] - 0.5).abs() < 1e-6);
                assert!((target[1] + 0.3).abs() < 1e-6);
                assert!((target[2] - 0.8).abs() < 1e-6);
                assert!((yaw_deg.unwrap() + 0.5f64.to_degrees()).abs() < 1e-4);
            }
            other => panic!("{other:?}"),
        }
        m.type_mask = T::POSITION_TARGET_TYPEMASK_X_IGNORE
            | T::POSITION_TARGET_TYPEMASK_Y_IGNORE
            | T::POSITION_TARGET_TYPEMASK_Z_IGNORE;
        m.vx = 0.2;
        m.vz = 0.1;
        m.coordinate_frame = MavFrame::MAV_FRAME_BODY_FRD;
        assert_eq!(
            of_position_target(&m).unwrap(),
            Target::Velocity {
                velocity: [0.2f32 as f64, 0.0, -0.1f32 as f64],
                body: true
            }
        );
        m.type_mask |= T::POSITION_TARGET_TYPEMASK_VX_IGNORE;
        assert!(of_position_target(&m).is_err());
        m.coordinate_frame = MavFrame::MAV_FRAME_GLOBAL;
        assert!(of_position_target(&m).is_err());
    }
}
