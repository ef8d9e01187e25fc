//! Commands to a running pipeline (`flightctl cmd`): what a client asks for, as the JSON text
//! of a control request ([`CommandText`]); the supervisor turns it into a [`Command`] with an id
//! and an apply tick and publishes it; the client waits for the commander's [`CommandAck`] of
//! that id and prints it.

use anyhow::{anyhow, bail, Result};
use ipc_types::*;
use serde::{Deserialize, Serialize};
use std::time::{Duration, Instant};

/// A command as a client asks for it (angles in degrees).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CommandText {
    /// One of [`command_kind::NAMES`] but "none".
    pub kind: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub yaw_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub speed: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub velocity: Option<[f64; 3]>,
    /// Velocity: `world` (default) or `body`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duration_s: Option<f64>,
    /// Mission: [x, y, height, yaw deg, hold s] per waypoint.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub waypoints: Vec<[f64; 5]>,
}

impl CommandText {
    pub fn of(kind: &str) -> CommandText {
        CommandText {
            kind: kind.into(),
            ..Default::default()
        }
    }

    /// The command with `id`, sent at `tick`, to apply from `apply_tick`; an error for a
    /// request that is not a command at all (an unknown kind, a missing argument). Values out
    /// of range are the commander's to refuse.
    pub fn to_command(&self, id: u64, tick: u64, apply_tick: u64) -> Result<Command> {
        let kind = command_kind::NAMES
            .iter()
            .position(|n| *n == self.kind && *n != "none")
            .ok_or_else(|| {
                anyhow!(
                    "unknown command `{}` (one of {})",
                    self.kind,
                    command_kind::NAMES[1..].join(", ")
                )
            })? as u64;
        let need = |what: &str, v: bool| {
            if v {
                Ok(())
            } else {
                Err(anyhow!("{} needs {what}", self.kind))
            }
        };
        use command_kind::*;
        match kind {
            TAKEOFF => need("a height (target[2])", self.target.is_some())?,
            GOTO => need("a target", self.target.is_some())?,
            VELOCITY => need(
                "a velocity and a duration",
                self.velocity.is_some() && self.duration_s.is_some(),
            )?,
            MISSION => need("waypoints", !self.waypoints.is_empty())?,
            _ => {}
        }
        if self.waypoints.len() > MAX_WAYPOINTS {
            bail!(
                "a mission holds at most {MAX_WAYPOINTS} waypoints, not {}",
                self.waypoints.len()
            );
        }
        let frame = match self.frame.as_deref() {
            None | Some("world") => frame::WORLD,
            Some("body") => frame::BODY,
            Some(f) => bail!("unknown frame `{f}` (world or body)"),
        };
        let mut c = Command {
            header: Header::at(tick),
            id,
            kind,
            apply_tick,
            target: self.target.unwrap_or_default(),
            yaw: self.yaw_deg.unwrap_or(0.0).to_radians(),
            yaw_set: self.yaw_deg.is_some() as u64,
            speed: self.speed.unwrap_or(0.0),
            velocity: self.velocity.unwrap_or_default(),
            frame,
            duration_s: self.duration_s.unwrap_or(0.0),
            count: self.waypoints.len() as u64,
            ..Default::default()
        };
        for (i, w) in self.waypoints.iter().enumerate() {
            c.wp_x[i] = w[0];
            c.wp_y[i] = w[1];
            c.wp_z[i] = w[2];
            c.wp_yaw[i] = w[3].to_radians();
            c.wp_hold[i] = w[4];
        }
        Ok(c)
    }
}

/// What the supervisor answered to a command request: the id it gave and the tick it applies
/// from.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct Sent {
    pub id: u64,
    pub apply_tick: u64,
}

/// Sends `cmd` to the supervisor of `pipeline` and waits up to `timeout` for the commander's
/// answer.
pub fn send(pipeline: &str, cmd: &CommandText, timeout: Duration) -> Result<CommandAck> {
    // listen before asking: the answer may come at once
    let acks = runtime::peek::Peek::<CommandAck>::open(pipeline)?
        .ok_or_else(|| anyhow!("pipeline `{pipeline}` has no commander (is it running?)"))?;
    send_with(&acks, pipeline, cmd, timeout)
}

/// [`send`] with the ack topic already open (a client that sends many keeps it open).
pub fn send_with(
    acks: &runtime::peek::Peek<CommandAck>,
    pipeline: &str,
    cmd: &CommandText,
    timeout: Duration,
) -> Result<CommandAck> {
    let text = serde_json::to_string(cmd)?;
    let req = ControlRequest::with_text(control::COMMAND, 0, &text).ok_or_else(|| {
        anyhow!(
            "the command is too long for a request ({} bytes)",
            text.len()
        )
    })?;
    let r = runtime::control::request(pipeline, req, Duration::from_secs(3))?;
    if r.ok == 0 {
        bail!("{}", r.text());
    }
    let sent: Sent = serde_json::from_str(&r.text())?;
    let t0 = Instant::now();
    loop {
        while let Some(a) = acks.take()? {
            if a.id == sent.id {
                return Ok(a);
            }
        }
        if t0.elapsed() > timeout {
            bail!(
                "no answer to command {} (id {}) within {:.1} s",
                cmd.kind,
                sent.id,
                timeout.as_secs_f64()
            );
        }
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// One line for people: `goto (id 3): accepted at tick 2500 (5.000 s)`.
pub fn describe(a: &CommandAck) -> String {
    let kind = command_kind::NAMES
        .get(a.kind as usize)
        .copied()
        .unwrap_or("?");
    format!(
        "{kind} (id {}): {} at tick {} ({:.3} s)",
        a.id,
        a.text(),
        a.header.tick,
        a.header.tick as f64 * TICK_S
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_request_becomes_a_command_or_a_clear_error() {
        let mut t = CommandText::of("goto");
        assert!(format!("{}", t.to_command(1, 0, 0).unwrap_err()).contains("needs a target"));
        t.target = Some([0.5, -0.5, 0.8]);
        t.yaw_deg = Some(90.0);
        let c = t.to_command(7, 100, 150).unwrap();
        assert_eq!((c.id, c.kind, c.apply_tick), (7, command_kind::GOTO, 150));
        assert_eq!(c.target, [0.5, -0.5, 0.8]);
        assert_eq!((c.yaw_set, c.yaw), (1, std::f64::consts::FRAC_PI_2));
        let e = CommandText::of("flip").to_command(1, 0, 0).unwrap_err();
        assert!(format!("{e}").contains("unknown command `flip`"), "{e}");
        let mut m = CommandText::of("mission");
        m.waypoints = vec![[0.0, 0.0, 1.0, 0.0, 1.0]; MAX_WAYPOINTS + 1];
        assert!(m.to_command(1, 0, 0).is_err());
        m.waypoints.truncate(2);
        assert_eq!(m.to_command(1, 0, 0).unwrap().count, 2);
        let mut v = CommandText::of("velocity");
        v.velocity = Some([0.2, 0.0, 0.0]);
        v.duration_s = Some(2.0);
        v.frame = Some("sideways".into());
        assert!(format!("{}", v.to_command(1, 0, 0).unwrap_err()).contains("unknown frame"));
        // the JSON of a request round-trips, and it fits a control request
        let text = serde_json::to_string(&m).unwrap();
        assert_eq!(serde_json::from_str::<CommandText>(&text).unwrap(), m);
        let mut full = CommandText::of("mission");
        full.waypoints = vec![[-0.999, -0.999, 1.799, -179.9, 10.5]; MAX_WAYPOINTS];
        let text = serde_json::to_string(&full).unwrap();
        assert!(
            ControlRequest::with_text(control::COMMAND, 0, &text).is_some(),
            "{}",
            text.len()
        );
    }
}
