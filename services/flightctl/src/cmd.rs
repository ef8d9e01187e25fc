//! `flightctl cmd`'s commands as the command requests a client sends ([`CommandText`]); a
//! mission from a mission file of ours or from a QGroundControl `.plan`.

use anyhow::Result;
use quad_client::command::CommandText;

/// The commands of `flightctl cmd` (x, y, height in m from the start point; x ahead, y left
/// of the start heading).
#[derive(Debug, clap::Subcommand)]
pub enum CmdWhat {
    /// Spin the motors up on the ground.
    Arm,
    /// Stop the motors (on the ground).
    Disarm,
    /// Take off to HEIGHT m (arming first).
    Takeoff { height: f64 },
    /// Land where the vehicle is.
    Land,
    /// Hold the position and height.
    Hold,
    /// Fly to (X, Y, Z) and hold there.
    Goto {
        #[arg(allow_hyphen_values = true)]
        x: f64,
        #[arg(allow_hyphen_values = true)]
        y: f64,
        z: f64,
        /// Heading to face, degrees from the start heading.
        #[arg(long, allow_hyphen_values = true)]
        yaw: Option<f64>,
        /// Speed, m/s (default: the commander's).
        #[arg(long)]
        speed: Option<f64>,
    },
    /// Fly at (VX, VY, VZ) m/s for a time, then hold.
    Vel {
        #[arg(allow_hyphen_values = true)]
        vx: f64,
        #[arg(allow_hyphen_values = true)]
        vy: f64,
        #[arg(allow_hyphen_values = true)]
        vz: f64,
        /// For this long, s.
        #[arg(long = "for")]
        duration: f64,
        /// In the vehicle's frame (x ahead, y left) instead of the start point's.
        #[arg(long)]
        body: bool,
    },
    /// Fly a mission file's waypoints, then hold at the last (e.g. config/square.toml, or a
    /// QGroundControl `.plan`: its simple items about its planned home position, the start point).
    Mission { file: std::path::PathBuf },
}

impl CmdWhat {
    /// The request the supervisor gets.
    pub fn text(&self) -> Result<CommandText> {
        Ok(match self {
            CmdWhat::Arm => CommandText::of("arm"),
            CmdWhat::Disarm => CommandText::of("disarm"),
            CmdWhat::Land => CommandText::of("land"),
            CmdWhat::Hold => CommandText::of("hold"),
            CmdWhat::Takeoff { height } => CommandText {
                target: Some([0.0, 0.0, *height]),
                ..CommandText::of("takeoff")
            },
            CmdWhat::Goto {
                x,
                y,
                z,
                yaw,
                speed,
            } => CommandText {
                target: Some([*x, *y, *z]),
                yaw_deg: *yaw,
                speed: *speed,
                ..CommandText::of("goto")
            },
            CmdWhat::Vel {
                vx,
                vy,
                vz,
                duration,
                body,
            } => CommandText {
                velocity: Some([*vx, *vy, *vz]),
                duration_s: Some(*duration),
                frame: Some(if *body { "body" } else { "world" }.into()),
                ..CommandText::of("velocity")
            },
            CmdWhat::Mission { file } if file.extension().is_some_and(|e| e == "plan") => {
                CommandText {
                    waypoints: quad_mavlink::plan_file::load(file, ipc_types::MAX_WAYPOINTS)?,
                    ..CommandText::of("mission")
                }
            }
            CmdWhat::Mission { file } => {
                let m = quad_config::MissionFile::load(file, ipc_types::MAX_WAYPOINTS)?;
                CommandText {
                    speed: m.speed,
                    waypoints: m.rows(),
                    ..CommandText::of("mission")
                }
            }
        })
    }
}
