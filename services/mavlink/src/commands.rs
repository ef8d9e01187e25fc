//! What a ground station asks for, in the stack's terms: COMMAND_LONG, COMMAND_INT and
//! SET_POSITION_TARGET_LOCAL_NED become the commander's commands ([`CommandText`], in the
//! stack's frame through [`super::ned`]), requests for a message become that message, a mode
//! becomes the bridge's to carry out ([`super::modes`]). Pure.

use super::modes::Mode;
use super::ned;
use ::mavlink::dialects::common::*;
use quad_client::command::CommandText;

/// What to do with a COMMAND_LONG or COMMAND_INT.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// Give the commander this command; answer with its verdict.
    Command(CommandText),
    /// Send this message (by its id) and answer ACCEPTED.
    Send(u32),
    /// Answer at once with this result (an unknown or malformed command).
    Refuse(MavResult, &'static str),
    /// Fly in this mode (MAV_CMD_DO_SET_MODE).
    Mode(Mode),
    /// Fly the uploaded mission from this item (MAV_CMD_MISSION_START).
    MissionStart(u16),
    /// Make this item the mission's current one (MAV_CMD_DO_SET_MISSION_CURRENT).
    SetCurrent(u16),
    /// Send message `id` every `interval_us` (-1: not at all, 0: its default rate).
    Interval { id: u32, interval_us: f64 },
}

/// The messages a ground station may ask for with MAV_CMD_REQUEST_MESSAGE.
pub const REQUESTABLE: &[u32] = &[
    0,   // HEARTBEAT
    1,   // SYS_STATUS
    24,  // GPS_RAW_INT
    30,  // ATTITUDE
    32,  // LOCAL_POSITION_NED
    33,  // GLOBAL_POSITION_INT
    42,  // MISSION_CURRENT
    148, // AUTOPILOT_VERSION
    242, // HOME_POSITION
    245, // EXTENDED_SYS_STATE
    300, // PROTOCOL_VERSION
];

/// What a command's meaning depends on besides its own fields.
#[derive(Debug, Clone, Copy)]
pub struct Context {
    /// The start point on the globe.
    pub geo: ned::Geodetic,
    /// The height of a take-off that gives none (the MIS_TAKEOFF_ALT parameter), m.
    pub takeoff_alt: f64,
    /// Where the setpoint is (x, y, height; the stack's frame): a position that gives no
    /// horizontal place or no height keeps this one's.
    pub here: [f64; 3],
}

/// How a command's position (x, y, z) is to be read.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Place {
    /// Latitude, longitude (deg), altitude above mean sea level (m).
    Amsl,
    /// Latitude, longitude (deg), altitude above the start point (m).
    Relative,
    /// North, east, down from the start point (m).
    Local,
}

/// A command's fields, from either message.
struct Args {
    command: MavCmd,
    p: [f32; 4],
    /// x, y as numbers of their unit (degrees, metres); NaN or 0: not given.
    x: f64,
    y: f64,
    z: f32,
    place: Place,
}

/// The place of a position in `frame` (of a COMMAND_INT or a mission item) and the scale of
/// its integer x and y, or `None` for a frame the vehicle does not fly in.
#[allow(deprecated)]
pub fn frame_place(frame: MavFrame) -> Option<(bool, f64)> {
    // (relative altitude?, scale of the integers; NaN: a local frame, metres × 1e4)
    use MavFrame::*;
    Some(match frame {
        MAV_FRAME_GLOBAL | MAV_FRAME_GLOBAL_INT => (false, 1e-7),
        MAV_FRAME_GLOBAL_RELATIVE_ALT | MAV_FRAME_GLOBAL_RELATIVE_ALT_INT => (true, 1e-7),
        MAV_FRAME_LOCAL_NED => (true, f64::NAN),
        _ => return None,
    })
}

/// The point (x, y, height; the stack's frame) of a position in `frame` (x, y integers as a
/// COMMAND_INT or MISSION_ITEM_INT carries them; 0, 0 keeps `here`'s place, a NaN z its
/// height), or `None` for a frame the vehicle does not fly in.
pub fn point_int(
    frame: MavFrame,
    x: i32,
    y: i32,
    z: f32,
    geo: &ned::Geodetic,
    here: [f64; 3],
) -> Option<[f64; 3]> {
    let (relative, scale) = frame_place(frame)?;
    let place = match (relative, scale.is_nan()) {
        (_, true) => Place::Local,
        (true, false) => Place::Relative,
        (false, false) => Place::Amsl,
    };
    // local frames: metres × 1e4
    let s = if scale.is_nan() { 1e-4 } else { scale };
    Some(point(place, x as f64 * s, y as f64 * s, z, geo, here))
}

fn point(place: Place, x: f64, y: f64, z: f32, geo: &ned::Geodetic, here: [f64; 3]) -> [f64; 3] {
    let given = x.is_finite() && y.is_finite() && (place == Place::Local || x != 0.0 || y != 0.0);
    let (px, py) = if !given {
        (here[0], here[1])
    } else if place == Place::Local {
        let v = ned::vector([x, y, 0.0]);
        (v[0], v[1])
    } else {
        let ne = geo.ned_of([x, y, geo.origin[2]]);
        let v = ned::vector([ne[0], ne[1], 0.0]);
        (v[0], v[1])
    };
    let z = z as f64;
    let height = if !z.is_finite() {
        here[2]
    } else {
        match place {
            Place::Amsl => z - geo.origin[2],
            Place::Relative => z,
            Place::Local => -z,
        }
    };
    [px, py, height]
}

/// The action of a COMMAND_LONG (the deprecated requests of a message too: ground stations
/// still send them). Positions are PX4's: latitude and longitude in degrees, altitude above
/// mean sea level (NAV_TAKEOFF's param7; NaN takes off to `ctx.takeoff_alt`).
pub fn of_command_long(c: &COMMAND_LONG_DATA, ctx: &Context) -> Action {
    let f = |x: f32| x as f64;
    of_args(
        &Args {
            command: c.command,
            p: [c.param1, c.param2, c.param3, c.param4],
            x: f(c.param5),
            y: f(c.param6),
            z: c.param7,
            place: Place::Amsl,
        },
        ctx,
    )
}

/// The action of a COMMAND_INT: DO_REPOSITION (a go-to), NAV_TAKEOFF, NAV_LAND and
/// DO_SET_MODE, with positions in the message's frame; anything else UNSUPPORTED.
pub fn of_command_int(c: &COMMAND_INT_DATA, ctx: &Context) -> Action {
    use MavCmd::*;
    if !matches!(
        c.command,
        MAV_CMD_DO_REPOSITION | MAV_CMD_NAV_TAKEOFF | MAV_CMD_NAV_LAND | MAV_CMD_DO_SET_MODE
    ) {
        return Action::Refuse(MavResult::MAV_RESULT_UNSUPPORTED, "unsupported command");
    }
    let Some((relative, scale)) = frame_place(c.frame) else {
        return Action::Refuse(
            MavResult::MAV_RESULT_UNSUPPORTED,
            "frame not supported (GLOBAL, GLOBAL_RELATIVE_ALT, their _INT, LOCAL_NED)",
        );
    };
    let (place, s) = match (relative, scale.is_nan()) {
        (_, true) => (Place::Local, 1e-4),
        (true, false) => (Place::Relative, scale),
        (false, false) => (Place::Amsl, scale),
    };
    of_args(
        &Args {
            command: c.command,
            p: [c.param1, c.param2, c.param3, c.param4],
            x: c.x as f64 * s,
            y: c.y as f64 * s,
            z: c.z,
            place,
        },
        ctx,
    )
}

/// A whole number >= 0 of a float parameter.
fn whole(x: f32) -> Option<u32> {
    (x.is_finite() && x >= 0.0 && x.fract() == 0.0 && x < 4.0e9).then_some(x as u32)
}

#[allow(deprecated)]
fn of_args(a: &Args, ctx: &Context) -> Action {
    use MavCmd::*;
    let [p1, p2, p3, p4] = a.p;
    match a.command {
        MAV_CMD_COMPONENT_ARM_DISARM => match p1 {
            x if x == 1.0 => Action::Command(CommandText::of("arm")),
            x if x == 0.0 => Action::Command(CommandText::of("disarm")),
            _ => Action::Refuse(MavResult::MAV_RESULT_DENIED, "param1 must be 0 or 1"),
        },
        MAV_CMD_NAV_TAKEOFF => {
            let height = if a.z.is_nan() {
                ctx.takeoff_alt
            } else {
                point(a.place, f64::NAN, f64::NAN, a.z, &ctx.geo, ctx.here)[2]
            };
            Action::Command(CommandText {
                target: Some([0.0, 0.0, height]),
                ..CommandText::of("takeoff")
            })
        }
        MAV_CMD_NAV_LAND => Action::Command(CommandText::of("land")),
        MAV_CMD_NAV_LOITER_UNLIM => Action::Command(CommandText::of("hold")),
        MAV_CMD_DO_REPOSITION => {
            let target = point(a.place, a.x, a.y, a.z, &ctx.geo, ctx.here);
            Action::Command(CommandText {
                target: Some(target),
                // MAVLink's yaw (rad, clockwise from north) as the stack's heading
                yaw_deg: p4.is_finite().then(|| ned::wrap(-(p4 as f64)).to_degrees()),
                speed: (p1.is_finite() && p1 > 0.0).then_some(p1 as f64),
                ..CommandText::of("goto")
            })
        }
        MAV_CMD_DO_SET_MODE => match Mode::of_request(p1, p2, p3) {
            Some(m) => Action::Mode(m),
            None => Action::Refuse(MavResult::MAV_RESULT_UNSUPPORTED, "mode not flown"),
        },
        MAV_CMD_MISSION_START => match p1 {
            x if x.is_nan() => Action::MissionStart(0),
            x => match whole(x) {
                Some(i) if i <= u16::MAX as u32 => Action::MissionStart(i as u16),
                _ => Action::Refuse(MavResult::MAV_RESULT_DENIED, "bad first item"),
            },
        },
        MAV_CMD_DO_SET_MISSION_CURRENT => match whole(p1) {
            Some(i) if i <= u16::MAX as u32 => Action::SetCurrent(i as u16),
            _ => Action::Refuse(MavResult::MAV_RESULT_DENIED, "bad item"),
        },
        MAV_CMD_SET_MESSAGE_INTERVAL => match whole(p1) {
            Some(id) if p2.is_finite() && p2 >= -1.0 => Action::Interval {
                id,
                interval_us: p2 as f64,
            },
            _ => Action::Refuse(MavResult::MAV_RESULT_DENIED, "bad message id or interval"),
        },
        MAV_CMD_REQUEST_MESSAGE => match whole(p1) {
            Some(id) if REQUESTABLE.contains(&id) => Action::Send(id),
            _ => Action::Refuse(MavResult::MAV_RESULT_DENIED, "message not available"),
        },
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

    fn ctx() -> Context {
        Context {
            geo: ned::Geodetic {
                origin: [47.397742, 8.545594, 488.0],
            },
            takeoff_alt: 0.5,
            here: [0.1, 0.2, 0.7],
        }
    }

    #[test]
    fn command_longs_map_to_commands() {
        use MavCmd::*;
        let a = |c| of_command_long(&c, &ctx());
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
        // MAVSDK's offboard.start(): DO_SET_MODE custom, main 6
        let mut m = long(MAV_CMD_DO_SET_MODE, 1.0, f32::NAN);
        m.param2 = 6.0;
        m.param3 = 0.0;
        assert_eq!(a(m.clone()), Action::Mode(Mode::Offboard));
        m.param2 = 4.0;
        m.param3 = 5.0; // return to launch
        assert!(matches!(
            a(m),
            Action::Refuse(MavResult::MAV_RESULT_UNSUPPORTED, _)
        ));
    }

    #[test]
    #[allow(deprecated)] // the _INT frames: still sent
    fn command_ints_read_their_frame() {
        use MavCmd::*;
        let c = ctx();
        // MAVSDK's goto_location: DO_REPOSITION in GLOBAL, altitude AMSL, yaw in radians
        let north = c.geo.of([0.5, -0.3, 0.0]);
        let int = |command, frame, x: f64, y: f64, z: f32| COMMAND_INT_DATA {
            command,
            frame,
            x: (x * 1e7).round() as i32,
            y: (y * 1e7).round() as i32,
            z,
            param1: f32::NAN,
            param4: 0.5,
            ..Default::default()
        };
        match of_command_int(
            &int(
                MAV_CMD_DO_REPOSITION,
                MavFrame::MAV_FRAME_GLOBAL,
                north[0],
                north[1],
                489.0,
            ),
            &c,
        ) {
            Action::Command(t) => {
                let p = t.target.unwrap();
                // 0.5 m north, 0.3 m west (left): the stack's x 0.5, y 0.3; 1 m up
                assert!(
                    (p[0] - 0.5).abs() < 0.01 && (p[1] - 0.3).abs() < 0.01,
                    "{p:?}"
                );
                assert!((p[2] - 1.0).abs() < 1e-4, "{p:?}");
                assert!((t.yaw_deg.unwrap() + 0.5f64.to_degrees()).abs() < 1e-4);
                assert_eq!(t.kind, "goto");
            }
            other => panic!("{other:?}"),
        }
        // a take-off 0.8 m above the start point, and 0,0 keeps the place
        match of_command_int(
            &int(
                MAV_CMD_NAV_TAKEOFF,
                MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                0.0,
                0.0,
                0.8,
            ),
            &c,
        ) {
            Action::Command(t) => assert!((t.target.unwrap()[2] - 0.8).abs() < 1e-6),
            other => panic!("{other:?}"),
        }
        match of_command_int(
            &int(
                MAV_CMD_DO_REPOSITION,
                MavFrame::MAV_FRAME_GLOBAL_INT,
                0.0,
                0.0,
                f32::NAN,
            ),
            &c,
        ) {
            Action::Command(t) => assert_eq!(t.target.unwrap(), c.here),
            other => panic!("{other:?}"),
        }
        assert!(matches!(
            of_command_int(
                &int(
                    MAV_CMD_COMPONENT_ARM_DISARM,
                    MavFrame::MAV_FRAME_GLOBAL,
                    0.0,
                    0.0,
                    0.0
                ),
                &c
            ),
            Action::Refuse(MavResult::MAV_RESULT_UNSUPPORTED, _)
        ));
        assert!(matches!(
            of_command_int(
                &int(
                    MAV_CMD_NAV_LAND,
                    MavFrame::MAV_FRAME_BODY_FRD,
                    0.0,
                    0.0,
                    0.0
                ),
                &c
            ),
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
