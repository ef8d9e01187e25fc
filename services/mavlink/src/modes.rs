//! Flight modes as ground stations read and set them: PX4's custom-mode layout
//! (`px4_custom_mode.h`: the main mode in bits 16..24, the sub mode in bits 24..32 of
//! HEARTBEAT's `custom_mode`, MAV_CMD_DO_SET_MODE's param2 and param3), which MAVSDK and
//! QGroundControl both decode. The commander has no modes of its own: the mode a ground
//! station sees is read from what the commander does ([`reported`]), and a mode it asks for
//! becomes a command ([`Mode::of_request`]). Pure.

use ipc_types::*;

/// PX4's main modes (the ones the bridge speaks).
pub mod main {
    pub const ALTCTL: u8 = 2;
    pub const POSCTL: u8 = 3;
    pub const AUTO: u8 = 4;
    pub const OFFBOARD: u8 = 6;
}

/// PX4's sub modes of AUTO.
pub mod sub {
    pub const READY: u8 = 1;
    pub const TAKEOFF: u8 = 2;
    pub const LOITER: u8 = 3;
    pub const MISSION: u8 = 4;
    pub const LAND: u8 = 6;
}

/// The modes of the vehicle as a ground station sees them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// On the ground, waiting for an arm or a take-off (AUTO READY: MAVSDK's "Ready").
    Ready,
    /// Spinning up and climbing (AUTO TAKEOFF).
    Takeoff,
    /// Holding or flying to a go-to target (AUTO LOITER: "Hold").
    Hold,
    /// Flying a mission's waypoints (AUTO MISSION).
    Mission,
    /// Following the ground station's setpoint stream (OFFBOARD).
    Offboard,
    /// Landing (AUTO LAND).
    Land,
}

impl Mode {
    /// (main, sub) in PX4's layout.
    pub fn px4(self) -> (u8, u8) {
        match self {
            Mode::Ready => (main::AUTO, sub::READY),
            Mode::Takeoff => (main::AUTO, sub::TAKEOFF),
            Mode::Hold => (main::AUTO, sub::LOITER),
            Mode::Mission => (main::AUTO, sub::MISSION),
            Mode::Offboard => (main::OFFBOARD, 0),
            Mode::Land => (main::AUTO, sub::LAND),
        }
    }

    /// HEARTBEAT's `custom_mode`: main << 16 | sub << 24.
    pub fn custom_mode(self) -> u32 {
        let (m, s) = self.px4();
        (m as u32) << 16 | (s as u32) << 24
    }

    /// The mode a MAV_CMD_DO_SET_MODE asks for (param2 main, param3 sub, with
    /// MAV_MODE_FLAG_CUSTOM_MODE_ENABLED in param1), or `None` for one the vehicle does not
    /// fly. Position and altitude control (manual modes) are taken as a hold: the vehicle
    /// has no stick input, so holding is what they do without one.
    pub fn of_request(base: f32, main_mode: f32, sub_mode: f32) -> Option<Mode> {
        const CUSTOM_MODE_ENABLED: u32 = 1;
        if !(base.is_finite() && base >= 0.0) || (base as u32) & CUSTOM_MODE_ENABLED == 0 {
            return None;
        }
        let whole = |x: f32| (x.is_finite() && x >= 0.0 && x.fract() == 0.0).then_some(x as u8);
        let m = whole(main_mode)?;
        let s = if sub_mode.is_nan() {
            0
        } else {
            whole(sub_mode)?
        };
        Some(match (m, s) {
            (main::ALTCTL | main::POSCTL, _) => Mode::Hold,
            (main::OFFBOARD, _) => Mode::Offboard,
            (main::AUTO, sub::LOITER) => Mode::Hold,
            (main::AUTO, sub::MISSION) => Mode::Mission,
            (main::AUTO, sub::TAKEOFF) => Mode::Takeoff,
            (main::AUTO, sub::LAND) => Mode::Land,
            (main::AUTO, sub::READY) => Mode::Ready,
            _ => return None,
        })
    }

    pub fn name(self) -> &'static str {
        match self {
            Mode::Ready => "ready",
            Mode::Takeoff => "takeoff",
            Mode::Hold => "hold",
            Mode::Mission => "mission",
            Mode::Offboard => "offboard",
            Mode::Land => "land",
        }
    }
}

/// The mode the commander's setpoint shows: its phase, whether it flies waypoints (a
/// mission of the configuration or a ground station's), and whether the ground station's
/// setpoint stream is flown (`offboard`, the bridge's own state).
pub fn reported(s: Option<&Setpoint>, offboard: bool) -> Mode {
    let Some(s) = s else {
        return Mode::Ready;
    };
    match s.phase {
        phase::SPIN_UP | phase::TAKE_OFF => Mode::Takeoff,
        phase::LAND => Mode::Land,
        phase::HOVER if offboard => Mode::Offboard,
        phase::HOVER if s.mission_index < s.mission_len || s.mode == mode::MISSION => Mode::Mission,
        phase::HOVER => Mode::Hold,
        _ => Mode::Ready,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn modes_go_both_ways_in_px4s_layout() {
        for m in [
            Mode::Ready,
            Mode::Takeoff,
            Mode::Hold,
            Mode::Mission,
            Mode::Offboard,
            Mode::Land,
        ] {
            let c = m.custom_mode();
            let (main, sub) = ((c >> 16) & 0xff, c >> 24);
            assert_eq!(Mode::of_request(1.0, main as f32, sub as f32), Some(m));
        }
        // PX4's own numbers: AUTO_LOITER is 0x03040000, OFFBOARD 0x00060000
        assert_eq!(Mode::Hold.custom_mode(), 0x0304_0000);
        assert_eq!(Mode::Offboard.custom_mode(), 0x0006_0000);
        // without the custom-mode flag, or an unknown mode: not flown
        assert_eq!(Mode::of_request(0.0, 4.0, 3.0), None);
        assert_eq!(Mode::of_request(1.0, 4.0, 5.0), None); // RTL
        assert_eq!(Mode::of_request(1.0, 1.0, 0.0), None); // manual
        assert_eq!(Mode::of_request(1.0, 3.0, f32::NAN), Some(Mode::Hold));
    }

    #[test]
    fn the_setpoint_shows_its_mode() {
        let mut s = Setpoint {
            phase: phase::HOVER,
            mode: mode::COMMANDED,
            ..Default::default()
        };
        assert_eq!(reported(Some(&s), false), Mode::Hold);
        assert_eq!(reported(Some(&s), true), Mode::Offboard);
        s.mission_len = 3;
        s.mission_index = 1;
        assert_eq!(reported(Some(&s), false), Mode::Mission);
        s.mission_index = 3;
        assert_eq!(reported(Some(&s), false), Mode::Hold);
        s.phase = phase::LAND;
        assert_eq!(reported(Some(&s), true), Mode::Land);
        s.phase = phase::IDLE;
        assert_eq!(reported(Some(&s), false), Mode::Ready);
        assert_eq!(reported(None, false), Mode::Ready);
    }
}
