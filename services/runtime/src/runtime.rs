//! The run loop: [`Runtime`], one process of the pipeline (its node, doorbells and counts), and
//! its loop ([`Runtime::run`], [`Runtime::run_phase`]), which polls, sleeps on doorbells or in
//! the WaitSet, and hands control to the stage's body after every wake-up.

use crate::bell;
use crate::domain::{domain_config, restrict_shm};
use crate::handover;
use crate::observer::is_observer;
use crate::pacing;
use crate::placement::{stages_share_a_cpu, tune_thread};
use crate::ports::Output;
use crate::settings;
use crate::spin::{anticipation_ns, spin_budget_ns, spin_for_input, Schedule, SPIN_LOCKSTEP_US};
use crate::wake::{bell_sleep_max, open_bells, Wake};
use crate::{Clock, CommonArgs};
use anyhow::{anyhow, Context, Result};
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use ipc_types::{Stage, StageStatus};
use std::time::Duration;

/// What the stage's body asks of the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Next {
    Continue,
    Stop,
}

/// One process of the pipeline.
pub struct Runtime {
    pub stage: Stage,
    pub pipeline: String,
    pub clock: Clock,
    pub instance: u64,
    pub config: Config,
    pub node: Node<ipc::Service>,
    pub(crate) lifecycle: Option<Output<StageStatus>>,
    pub(crate) steps: u64,
    pub(crate) rejected: u64,
    pub(crate) last_tick: u64,
    pub(crate) last_beat: Option<u64>,
    /// The pipeline's doorbells ([`bell`]; `QUAD_BELLS=0`: none).
    pub(crate) bells: Option<std::sync::Arc<bell::Bells>>,
    /// Loans a sample ahead for one of this process's outputs; false once the output is gone.
    pub(crate) prepares: std::cell::RefCell<Vec<Box<dyn Fn() -> bool>>>,
    /// Whether [`Runtime::enter_realtime`] is still to come (at the first loop's start).
    pub(crate) realtime_due: bool,
    /// Whether this thread is under SCHED_FIFO ([`Runtime::enter_realtime`] took it).
    pub(crate) fifo: bool,
}

impl Runtime {
    /// Creates the node in the pipeline's domain (cleaning dead nodes first). A process whose
    /// settings hold a bad value ([`settings::check`]) is refused before anything is opened.
    pub fn new(stage: Stage, args: &CommonArgs) -> Result<Runtime> {
        settings::check().with_context(|| format!("{} cannot start", stage.name()))?;
        settings::check_layout_version()
            .with_context(|| format!("{} cannot start", stage.name()))?;
        let config = domain_config(&args.pipeline)?;
        let instance = if args.instance != 0 {
            args.instance
        } else {
            (std::process::id() as u64) << 16 | stage as u64
        };
        let name = format!("{}-{}", stage.name(), instance);
        let node = NodeBuilder::new()
            .name(&NodeName::new(&name).map_err(|e| anyhow!("node name {name}: {e:?}"))?)
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<ipc::Service>()
            .map_err(|e| {
                anyhow!(
                    "cannot create node {name} in pipeline `{}`: {e:?}",
                    args.pipeline
                )
            })?;
        let _ = node.try_cleanup_dead_nodes();
        restrict_shm(&args.pipeline);
        let bells = open_bells(&args.pipeline);
        tune_thread(stage, args.clock, bells.is_some());
        let mut rt = Runtime {
            stage,
            pipeline: args.pipeline.clone(),
            clock: args.clock,
            instance,
            config,
            node,
            lifecycle: None,
            steps: 0,
            rejected: 0,
            last_tick: 0,
            last_beat: None,
            bells,
            prepares: Default::default(),
            realtime_due: true,
            fifo: false,
        };
        rt.lifecycle = Some(rt.publisher::<StageStatus>()?);
        Ok(rt)
    }

    /// The WaitSet loop: sleeps until one of `inputs` is notified (or `timeout` passes), consumes
    /// the events, then calls `body`, which must drain its inputs fully. Ends on SIGINT/SIGTERM
    /// or when `body` returns [`Next::Stop`].
    pub fn run(
        &mut self,
        inputs: &[&dyn Wake],
        timeout: Duration,
        mut body: impl FnMut(&mut Runtime) -> Result<Next>,
    ) -> Result<()> {
        self.announce();
        if self.run_phase(inputs, timeout, &mut body)? {
            tracing::info!("{}: termination requested", self.stage.name());
        }
        self.finish(0)
    }

    /// One phase of the loop (a shadow instance runs two: shadow, then live, each waking on
    /// its own inputs): calls `body` once, then after every wake-up, until `body` returns
    /// [`Next::Stop`] (`Ok(false)`) or SIGINT/SIGTERM arrives (`Ok(true)`).
    pub fn run_phase(
        &mut self,
        inputs: &[&dyn Wake],
        timeout: Duration,
        mut body: impl FnMut(&mut Runtime) -> Result<Next>,
    ) -> Result<bool> {
        let waitset = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<ipc::Service>()
            .map_err(|e| anyhow!("waitset: {e:?}"))?;
        let mut guards = Vec::new();
        for i in inputs {
            guards.push(
                waitset
                    .attach_notification(i.listener())
                    .map_err(|e| anyhow!("waitset attach: {e:?}"))?,
            );
        }
        // the plant and the stages (not the observers) sleep on their inputs' doorbells
        // instead of the WaitSet
        let bells = self.bells.clone().filter(|_| !is_observer(self.stage));
        let mut triggers: Vec<&dyn Wake> =
            inputs.iter().copied().filter(|i| i.triggers()).collect();
        if triggers.is_empty() {
            triggers = inputs.to_vec();
        }
        let topics: Option<Vec<usize>> = bells
            .as_ref()
            .filter(|_| triggers.len() <= bell::MAX_WAIT)
            .and_then(|_| triggers.iter().map(|i| i.topic()).collect());
        // the bells' counts before each drain (see `bell`)
        let snapshot = || match (&bells, &topics) {
            (Some(b), Some(t)) => b.snapshot(t),
            _ => bell::Snapshot::default(),
        };
        let mut since = snapshot();
        // timeouts that found an input waiting without a ring: a publisher that does not ring
        // (warned once, at the third: one sample can come silently, handed over as history)
        const SILENT_WARN: u32 = 3;
        let mut silent = 0u32;
        // inputs may already hold samples (history, or sent before we attached)
        if body(self)? == Next::Stop {
            return Ok(false);
        }
        let spin = spin_budget_ns(self.clock, self.stage, self.bells.is_some());
        // on the shared CPU: the hand-over the plant measured, read at every wait
        let follow = bells.clone().filter(|_| self.follows_handover());
        // observers wake in batches (ObserverBatch); only the control chain anticipates
        let lead = if is_observer(self.stage) {
            0
        } else {
            anticipation_ns(self.clock)
        };
        let mut schedule = Schedule::default();
        let primary_pending =
            |lead: u64| lead > 0 && inputs.first().and_then(|i| i.pending()) == Some(true);
        // bodies in a row that found an input at once and stepped nothing: an input the body
        // does not take (a shell's bug) would make this loop busy without ever giving up the CPU,
        // which under SCHED_FIFO on a pinned CPU starves the processes beside it; from the third
        // such turn on, each gives the CPU up first
        let mut idle_turns = 0u32;
        self.enter_realtime();
        loop {
            if idle_turns >= 3 {
                std::thread::yield_now();
            }
            let spin = match &follow {
                Some(b) => match b.handover() {
                    handover::Handover::Yield => SPIN_LOCKSTEP_US * 1000,
                    handover::Handover::Sleep => 0,
                },
                None => spin,
            };
            let mut found = spin_for_input(inputs, spin);
            if !found && lead > 0 {
                if let Some(next) = schedule.due(self.last_tick + 1) {
                    // sleep (hrtimer, µs) until shortly before the primary's next sample is
                    // due, then poll for it
                    if pacing::now_ns() + lead < next {
                        pacing::sleep_until(next - lead);
                        // time to spare before the input (unless the sleep overran into it):
                        // the next outputs' loans
                        if !inputs.iter().any(|i| i.pending() == Some(true)) {
                            self.prepare_outputs();
                        }
                    }
                    let now = pacing::now_ns();
                    found = spin_for_input(inputs, (next + lead).saturating_sub(now).max(1));
                }
            }
            if let (false, Some(b), Some(t)) = (found, &bells, &topics) {
                // as after a WaitSet timeout, the body runs even when nothing came; at most
                // bell_sleep_max, so that a publisher that does not ring (a process started
                // with QUAD_BELLS=0, a binary built without doorbells) slows the chain
                // instead of stalling it
                let max = timeout.min(bell_sleep_max(self.clock)).as_nanos() as u64;
                if b.wait_since(t, &since, max) == bell::Rung::Timeout
                    && silent < SILENT_WARN
                    && triggers.iter().any(|i| i.pending() == Some(true))
                    // (and still no ring: not one that came just after the timeout)
                    && b.snapshot(t) == since
                {
                    silent += 1;
                }
                if silent == SILENT_WARN {
                    silent += 1;
                    tracing::warn!(
                        "{}: an input arrived without ringing its doorbell (a publisher started with {}=0, or built without doorbells): its samples are read up to {} ms late",
                        self.stage.name(),
                        settings::BELLS.name,
                        max / 1_000_000
                    );
                }
                found = true;
            }
            if found {
                // (this consumes the request, as the WaitSet's own check does). Checked on every
                // turn: a signal that came while the body ran interrupts no later sleep, and
                // the other stages' EXIT messages ring their lifecycle bell at shutdown
                if iceoryx2_bb_posix::signal::SignalHandler::termination_requested() {
                    return Ok(true);
                }
                // (no clock read unless anticipating: lockstep's hot path)
                let (at, before) = (primary_pending(lead).then(pacing::now_ns), self.last_tick);
                let steps = self.steps;
                since = snapshot();
                if body(self)? == Next::Stop {
                    return Ok(false);
                }
                idle_turns = if self.steps == steps {
                    idle_turns.saturating_add(1)
                } else {
                    0
                };
                // one tick stepped: `at` is its arrival (a backlog's newest may have come later)
                if let Some(at) = at.filter(|_| self.last_tick == before + 1) {
                    schedule.observe(at, self.last_tick);
                }
                continue;
            }
            let r = waitset
                .wait_and_process_once_with_timeout(
                    |id| {
                        // empty only the listener that fired (a system call each): the others
                        // have nothing to read, and the callback runs once per fired listener
                        for (i, g) in inputs.iter().zip(&guards) {
                            if id.has_event_from(g) {
                                let _ = i.listener().try_wait(|_| {});
                            }
                        }
                        CallbackProgression::Continue
                    },
                    timeout,
                )
                .map_err(|e| anyhow!("waitset: {e:?}"))?;
            match r {
                WaitSetRunResult::TerminationRequest => return Ok(true),
                _ => {
                    let (at, before) = (primary_pending(lead).then(pacing::now_ns), self.last_tick);
                    since = snapshot();
                    if body(self)? == Next::Stop {
                        return Ok(false);
                    }
                    if let Some(at) = at.filter(|_| self.last_tick == before + 1) {
                        schedule.observe(at, self.last_tick);
                    }
                }
            }
        }
    }

    /// Whether this process hands ticks on as the plant measures ([`handover`]): lockstep, the
    /// plant or a stage on the stages' shared CPU with doorbells, and neither `QUAD_SPIN_US` nor
    /// `QUAD_HANDOVER` (other than `auto`) set.
    pub fn follows_handover(&self) -> bool {
        self.clock == Clock::Lockstep
            && !is_observer(self.stage)
            && stages_share_a_cpu()
            && self.bells.is_some()
            && !settings::SPIN_US.is_set()
            && match handover::fixed() {
                Ok(f) => f.is_none(),
                Err(e) => {
                    tracing::warn!("{e:#}: following the plant's measurement");
                    true
                }
            }
    }

    /// The pipeline's doorbells, if this process uses them.
    pub fn bells(&self) -> Option<&bell::Bells> {
        self.bells.as_deref()
    }

    /// The tick of the last step (0 before the first).
    pub fn last_tick(&self) -> u64 {
        self.last_tick
    }

    pub fn steps(&self) -> u64 {
        self.steps
    }
}

/// Context for errors: the stage and pipeline.
pub trait StageContext<T> {
    fn stage_ctx(self, rt: &Runtime) -> Result<T>;
}
impl<T> StageContext<T> for Result<T> {
    fn stage_ctx(self, rt: &Runtime) -> Result<T> {
        self.with_context(|| format!("{} in pipeline {}", rt.stage.name(), rt.pipeline))
    }
}
