//! Lifecycle publishing: a process's START, heartbeats, rejected inputs and EXIT on the
//! lifecycle topic, and events the supervisor reports about other processes.

use crate::runtime::Runtime;
use anyhow::Result;
use ipc_types::{lifecycle, Header, Invalid, Stage, StageStatus, HEARTBEAT_TICKS, LAYOUT_VERSION};

impl Runtime {
    /// Publishes a lifecycle event of this instance.
    pub fn lifecycle(&mut self, event: u64, status: i64, text: &str) {
        self.lifecycle_of(self.stage, std::process::id() as u64, event, status, text)
    }

    /// Publishes a lifecycle event about another process (the supervisor reports restarts and
    /// exits of the stages it watches).
    pub fn lifecycle_of(&mut self, stage: Stage, pid: u64, event: u64, status: i64, text: &str) {
        let mut m = StageStatus {
            header: Header::at(self.last_tick),
            stage: stage as u64,
            event,
            pid,
            status,
            steps: self.steps,
            rejected: self.rejected,
            layout_version: LAYOUT_VERSION,
            ..Default::default()
        };
        m.set_text(text);
        if let Some(l) = self.lifecycle.as_mut() {
            if let Err(e) = l.publish(m) {
                tracing::warn!("lifecycle publish failed: {e}");
            }
        }
    }

    /// Records that the stage stepped on `tick` (heartbeat every [`HEARTBEAT_TICKS`]).
    pub fn stepped(&mut self, tick: u64) {
        self.steps += 1;
        self.last_tick = tick;
        if self.last_beat.is_none_or(|b| tick >= b + HEARTBEAT_TICKS) {
            self.last_beat = Some(tick);
            self.lifecycle(lifecycle::HEARTBEAT, 0, "");
        }
    }

    /// Counts a rejected input; logs once per burst.
    pub fn rejected(&mut self, topic: &str, why: &Invalid) {
        self.rejected += 1;
        if self.rejected.is_power_of_two() {
            tracing::warn!(
                "{}: rejected input on {topic}: {why} ({} so far)",
                self.stage.name(),
                self.rejected
            );
            self.lifecycle(
                lifecycle::REJECTED_INPUT,
                0,
                &format!("{topic}: {}", why.field),
            );
        }
    }

    /// Sets the tick stamped on lifecycle events (the supervisor follows the plant's time).
    pub fn set_tick(&mut self, tick: u64) {
        self.last_tick = tick;
    }

    /// Publishes START (with the binary's path) and logs it.
    pub fn announce(&mut self) {
        self.lifecycle(
            lifecycle::START,
            0,
            &std::env::current_exe()
                .map(|p| p.display().to_string())
                .unwrap_or_default(),
        );
        tracing::info!(
            "{} started (instance {}, pipeline {}, {:?})",
            self.stage.name(),
            self.instance,
            self.pipeline,
            self.clock
        );
    }

    /// Publishes EXIT and logs the counts.
    pub fn finish(&mut self, status: i64) -> Result<()> {
        self.lifecycle(lifecycle::EXIT, status, "");
        self.leave_realtime();
        tracing::info!(
            "{} exits after {} steps ({} inputs rejected)",
            self.stage.name(),
            self.steps,
            self.rejected
        );
        Ok(())
    }
}
