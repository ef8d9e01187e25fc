//! The supervisor's side of commands: it is the one writer of `quad/command`. A client's
//! request ([`crate::command::CommandText`]) gets the next id and the tick it applies from —
//! in lockstep one ahead of anything the controller can have stepped (the newest tick the
//! monitor saw, plus the observer window the plant may be ahead of it, plus
//! `commander.lead_s`), so that a run with the same commands is the same run; in real time on
//! arrival — and is published. The commander answers on `quad/command_ack`, which the client
//! reads itself.

use crate::command::{CommandText, Sent};
use anyhow::Result;
use ipc_types::*;
use runtime::{Clock, Output, Runtime};

pub(super) struct Commands {
    out: Output<Command>,
    next_id: u64,
    clock: Clock,
    lead_ticks: u64,
}

impl Commands {
    pub fn new(sup: &Runtime, clock: Clock, lead_s: f64) -> Result<Commands> {
        Ok(Commands {
            out: sup.publisher::<Command>()?,
            next_id: 1,
            clock,
            lead_ticks: (lead_s / TICK_S).round() as u64,
        })
    }

    /// Answers a command request at the newest tick `tick`: published with its id, or refused
    /// as no command at all.
    pub fn answer(&mut self, req: &ControlRequest, tick: u64) -> ControlResponse {
        match self.send(&req.text(), tick) {
            Ok(sent) => {
                ControlResponse::new(true, &serde_json::to_string(&sent).unwrap_or_default())
            }
            Err(e) => ControlResponse::new(false, &format!("{e:#}")),
        }
    }

    fn send(&mut self, text: &str, tick: u64) -> Result<Sent> {
        let asked: CommandText =
            serde_json::from_str(text).map_err(|e| anyhow::anyhow!("bad command request: {e}"))?;
        let apply_tick = match self.clock {
            Clock::Lockstep => tick + OBSERVER_WINDOW + self.lead_ticks,
            _ => 0,
        };
        let c = asked.to_command(self.next_id, tick, apply_tick)?;
        self.out.publish(c)?;
        self.next_id += 1;
        tracing::info!(
            "supervisor: command {} (id {}) sent at tick {tick}, applies from tick {apply_tick}",
            asked.kind,
            c.id
        );
        Ok(Sent {
            id: c.id,
            apply_tick,
        })
    }
}
