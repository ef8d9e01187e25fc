//! The shell every stage of the stack runs in: it opens the stage's inputs and outputs from its
//! entry in the stack table ([`ipc_types::STACK`]), resumes from the supervisor's resume files
//! or, as a hot-swap shadow, from the old instance's output, joins the secondary inputs by tick
//! (lockstep: the due sample of the tick; real time: the newest up to it), validates inputs,
//! steps, publishes, and hands over to a shadow of its own. What a stage does with its joined
//! inputs is its [`StageLogic`] ([`crate::logic`]).

use crate::io::{Inputs, Outputs};
use anyhow::{ensure, Result};
use ipc_types::*;
use runtime::swap::{Retire, Shadow};
use runtime::{Clock, DueWait, Next, OnDueTicks, Passive, Pending, Runtime, Wake};
use std::path::Path;
use std::time::Duration;

/// Wake at least this often when no input arrives (heartbeat, shutdown checks).
const IDLE: Duration = Duration::from_millis(100);
/// Input buffer: room for the whole history a restarted instance asks for, and more.
pub const BUF: usize = 2 * RESUME_HISTORY;
/// Past samples asked for on connection: a restarted instance steps every input after its
/// predecessor's last output (samples up to that output's tick are dropped).
pub const HISTORY: usize = RESUME_HISTORY;

/// The samples of an input tuple (one `Option` per input).
pub type Samples<I> = <I as Inputs>::Samples;
/// The queues of an input tuple (one [`Pending`] per input).
pub type Queues<I> = <I as Inputs>::Queues;
/// The state message of a stage (its first output).
pub type StateOf<L> = <<L as StageLogic>::Out as Outputs>::State;

/// What one stage does in the shell: its library's state, built fresh or from the last state
/// output, and how a primary sample with the secondary samples of its tick maps to the
/// library's `step` and to the stage's outputs. The types must be the stage's entry in the
/// stack table ([`StageLogic::spec`], checked at start).
pub trait StageLogic {
    /// The input stepped on.
    type Primary: Message;
    /// The secondary inputs, joined with the primary sample's tick.
    type Joined: Inputs;
    /// Real time only: inputs read as they come, every turn.
    type Extra: Inputs;
    /// The outputs of one step, in publishing order.
    type Out: Outputs;
    /// The stage library's state.
    type Library;

    /// The stage's entry in the stack table (or a test stage's own).
    fn spec() -> &'static StageSpec;
    /// Past samples asked for on connection to `topic`.
    fn history(_topic: &TopicSpec) -> usize {
        HISTORY
    }
    /// The state of a first instance.
    fn fresh(&mut self) -> Self::Library;
    /// The state continuing from the previous instance's last state output and the last
    /// secondary samples up to it (those the supervisor saved, or, for a shadow, those queued).
    fn resume(&mut self, last: &StateOf<Self>, joined: &Samples<Self::Joined>) -> Self::Library;
    /// A shadow: whether it can start from the old instance's output of tick `j`, i.e. every
    /// input from `j + 1` on is at hand (default: every queue begins at `j + 1` or before).
    fn can_start(j: u64, primary: &Pending<Self::Primary>, joined: &Queues<Self::Joined>) -> bool {
        primary.front_tick().is_some_and(|f| f <= j + 1) && Self::Joined::at_hand(joined, j)
    }
    /// One step on a valid primary sample (secondary samples that failed validation are none).
    fn step(
        &mut self,
        lib: &mut Self::Library,
        primary: &Self::Primary,
        joined: Samples<Self::Joined>,
    ) -> Option<Self::Out>;
    /// The answer to a primary sample that failed validation (already counted).
    fn reject(
        &mut self,
        lib: &mut Self::Library,
        primary: &Self::Primary,
        joined: Samples<Self::Joined>,
    ) -> Option<Self::Out>;
    /// Lifecycle events of a step's outputs, before they are published; a live instance only
    /// (a shadow's old instance announces them).
    fn announce(&mut self, _rt: &mut Runtime, _out: &Self::Out) {}
    /// Real time, every turn: the samples taken off the extra inputs.
    fn observe(&mut self, _rt: &mut Runtime, _extra: <Self::Extra as Inputs>::Taken) {}
    /// A stage with commands (the table's `commands`): applies `c` on `tick`, before that
    /// tick's step; its answer, or `None` for a command a predecessor applied already.
    fn command(
        &mut self,
        _lib: &mut Self::Library,
        _c: &Command,
        _tick: u64,
    ) -> Option<CommandAck> {
        None
    }
    /// Every turn with state, before the steps.
    fn before_steps(&mut self, _lib: &mut Self::Library) {}
    /// Every turn with state, after the steps (outputs of the stage's own besides the steps').
    fn after_steps(
        &mut self,
        _rt: &mut Runtime,
        _lib: &mut Self::Library,
        _out: &mut <Self::Out as Outputs>::Ports,
    ) -> Result<()> {
        Ok(())
    }
}

/// Whether the logic's types are its entry of the stack table, topic for topic.
pub fn check<L: StageLogic>() -> Result<()> {
    let spec = L::spec();
    let names = |v: &[&TopicSpec]| v.iter().map(|t| t.name).collect::<Vec<_>>();
    let ours = (
        L::Primary::TOPIC.name,
        names(&L::Joined::topics()),
        names(&L::Extra::topics()),
        names(&L::Out::topics()),
    );
    let table = (
        spec.primary.name,
        names(spec.secondary),
        names(spec.realtime),
        names(spec.outputs),
    );
    ensure!(
        ours == table,
        "{}: the shell's inputs and outputs {ours:?} are not the stack table's {table:?}",
        spec.name()
    );
    Ok(())
}

/// Validates an input sample; a bad one is counted (and logged once per burst).
pub fn valid<T: Message>(rt: &mut Runtime, m: &T) -> bool {
    match m.validate() {
        Ok(()) => true,
        Err(why) => {
            rt.rejected(T::TOPIC.name, &why);
            false
        }
    }
}

/// The last message `T` of this stage's previous instance, if the supervisor saved one.
pub fn last<T: Message>(dir: Option<&Path>, stage: Stage) -> Result<Option<T>> {
    match dir {
        Some(d) => {
            let m = runtime::resume::load::<T>(d, stage)?;
            if let Some(m) = &m {
                tracing::info!("{}: resuming after tick {}", stage.name(), m.header().tick);
            }
            Ok(m)
        }
        None => Ok(None),
    }
}

/// How this instance starts: after a previous one (its resume files), as a hot-swap shadow of
/// a running one, or fresh.
pub struct Start<'a> {
    /// Folder of the resume files the supervisor wrote when the previous instance died.
    pub resume: Option<&'a Path>,
    /// The running instance this one shadows until it takes over.
    pub shadow_of: Option<u64>,
}

/// Runs stage `L` until SIGTERM or until a shadow of its own takes over.
///
/// Every turn: drains the primary input, then the secondary ones (in the table's order: a
/// secondary sample of a tick is sent before the primary sample of that tick, unless it is
/// computed beside this stage); in real time takes the extra inputs; as a shadow without state,
/// waits for an output of the old instance to start from; drops the samples up to the tick the
/// state is from; then steps every primary sample whose secondary samples are at hand (every
/// secondary ready before any is joined: a sample taken while another is missing would be gone
/// when the step is tried again), publishes, and as a shadow compares its state outputs with
/// the old instance's until the hand-over. With no new input it refreshes its outputs'
/// connections (a restarted consumer gets the history while the pipeline waits).
pub fn run<L: StageLogic>(rt: &mut Runtime, start: &Start, mut logic: L) -> Result<()> {
    check::<L>()?;
    let spec = L::spec();
    let clock = rt.clock;
    let primary_in = rt.subscriber::<L::Primary>(BUF, L::history(L::Primary::TOPIC))?;
    let joined_in = L::Joined::open(rt, L::history)?;
    let extra_in = (clock == Clock::Realtime)
        .then(|| L::Extra::open(rt, L::history))
        .transpose()?;
    let mut out = L::Out::open(rt)?;
    // commands and their answers, where the table gives the stage some
    let mut commands = match spec.commands {
        Some((c, a)) => {
            ensure!(
                c.name == COMMAND.name && a.name == COMMAND_ACK.name,
                "{}: commands are {} and {}",
                spec.name(),
                COMMAND.name,
                COMMAND_ACK.name
            );
            Some((
                rt.subscriber::<Command>(BUF, L::history(&COMMAND))?,
                rt.publisher::<CommandAck>()?,
            ))
        }
        None => None,
    };
    let mut commands_in: Vec<Command> = Vec::new();
    let retire = Retire::new(rt)?;
    let shadow = start
        .shadow_of
        .map(|old| Shadow::<StateOf<L>>::new(rt, old))
        .transpose()?;
    if shadow.is_some() {
        L::Out::hold(&mut out);
    }
    // (a shadow takes its state from the old instance's output instead)
    let prev = match shadow {
        Some(_) => None,
        None => last::<StateOf<L>>(start.resume, spec.stage)?,
    };
    let mut done = prev.map(|p| p.header().tick);
    let mut lib = match (&prev, &shadow) {
        (Some(p), _) => {
            let joined = L::Joined::resume(start.resume, spec.stage)?;
            Some(logic.resume(p, &joined))
        }
        (None, None) => Some(logic.fresh()),
        (None, Some(_)) => None,
    };
    let mut primary = Pending::<L::Primary>::default();
    let mut joined = Queues::<L::Joined>::default();
    // real time: a short wait for the due sample of a secondary computed beside this stage
    let mut waits: Vec<Option<DueWait>> = spec
        .secondary
        .iter()
        .map(|t| spec.beside(t).then(|| DueWait::new(clock)))
        .collect();
    // the primary wakes the stage on every sample, or, where the runtime has a due-tick bell
    // for it and the state output (heightflow in lockstep), only on the state's due ticks
    let primary_wake = OnDueTicks::new(&primary_in, spec.primary, spec.state(), rt);
    // a secondary sample sent before the primary sample of its tick never completes a step
    let joined_wakers = L::Joined::wakers(&joined_in);
    let passive: Vec<Passive> = joined_wakers.iter().map(|w| Passive(*w)).collect();
    let mut inputs: Vec<&dyn Wake> = vec![&primary_wake];
    for (i, t) in spec.secondary.iter().enumerate() {
        inputs.push(if spec.beside(t) {
            joined_wakers[i]
        } else {
            &passive[i]
        });
    }
    if let Some(x) = &extra_in {
        inputs.extend(L::Extra::wakers(x));
    }
    let r = drive(rt, &inputs, &retire, shadow.as_ref(), |rt, sh| {
        primary_wake.watch(rt);
        let n = primary_in.drain_into(&mut primary)? + L::Joined::drain(&joined_in, &mut joined)?;
        if let Some((cin, _)) = &commands {
            while let Some(c) = cin.take()? {
                commands_in.push(c);
            }
        }
        if let Some(x) = &extra_in {
            logic.observe(rt, L::Extra::take_all(x)?);
        }
        if let Some(sh) = sh {
            if !sh.started() {
                let Some(s) = sh.start(|j| L::can_start(j, &primary, &joined))? else {
                    return Ok(Next::Continue);
                };
                let j = s.header().tick;
                let last_joined = L::Joined::newest_upto(&mut joined, j);
                lib = Some(logic.resume(&s, &last_joined));
                done = Some(j);
            }
        }
        if let Some(d) = done {
            // the samples the previous (or old) instance has stepped (in real time a join takes
            // the newest sample up to the tick: one left from the topic's history would be
            // applied a second time)
            primary.drop_before(d + 1);
            L::Joined::drop_before(&mut joined, d + 1);
        }
        let state = lib.as_mut().expect("state");
        logic.before_steps(state);
        while let Some(k) = primary.front_tick() {
            L::Joined::wait_due(&joined_in, &mut joined, &mut waits, rt, k)?;
            if !L::Joined::ready(&mut joined, k, rt.clock) {
                break; // lockstep: a due secondary sample has not arrived yet
            }
            let got = L::Joined::join(&mut joined, k, rt.clock);
            let p = primary.pop().expect("queued");
            // the commands due by this tick, in the order they were sent
            if let Some((_, acks)) = commands.as_mut().filter(|_| !commands_in.is_empty()) {
                let (due, later): (Vec<Command>, Vec<Command>) = std::mem::take(&mut commands_in)
                    .into_iter()
                    .partition(|c| c.apply_tick <= k);
                commands_in = later;
                for c in due {
                    if let Some(a) = logic.command(state, &c, k) {
                        if sh.is_none() {
                            acks.publish(a)?;
                        }
                    }
                }
            }
            // secondary samples that fail validation count as absent
            let got = L::Joined::valid(rt, got);
            let o = if valid(rt, &p) {
                logic.step(state, &p, got)
            } else {
                logic.reject(state, &p, got)
            };
            if let Some(o) = o {
                match sh {
                    Some(sh) => sh.record(o.state()),
                    None => logic.announce(rt, &o),
                }
                o.publish(&mut out)?;
            }
            rt.stepped(k);
        }
        logic.after_steps(rt, state, &mut out)?;
        if let Some(sh) = sh {
            let lost = primary_in.lost() + L::Joined::lost(&joined_in);
            if let Some(h) = sh.poll(rt, primary.is_empty(), lost)? {
                L::Out::release(&mut out, h)?;
                return Ok(Next::Stop);
            }
            if !sh.started() {
                lib = None; // resynchronising
                done = None;
            }
        }
        if n == 0 {
            L::Out::refresh(&out);
        }
        Ok(Next::Continue)
    });
    if clock == Clock::Realtime {
        for (w, t) in waits.iter().zip(spec.secondary) {
            if let Some(w) = w {
                let (waits, ran_out) = w.counts();
                tracing::info!(
                    "{}: waited for a due {} {waits} times ({ran_out} ran out)",
                    spec.name(),
                    t.name
                );
            }
        }
    }
    r
}

/// Runs a stage's loop: as a shadow first when `shadow` is given (waking also on the old
/// instance's output and the lifecycle topic) until it takes over, then live until SIGTERM or
/// until a shadow of its own takes over. `body(rt, shadow)` drains the inputs and steps.
fn drive_phases<S: Message>(
    rt: &mut Runtime,
    inputs: &[&dyn Wake],
    retire: &Retire,
    shadow: Option<&Shadow<S>>,
    mut body: impl FnMut(&mut Runtime, Option<&Shadow<S>>) -> Result<Next>,
) -> Result<()> {
    rt.announce();
    let mut live: Vec<&dyn Wake> = inputs.to_vec();
    live.push(retire.waker());
    let mut terminated = false;
    if let Some(sh) = shadow {
        // (not the retire waker: a shadow retires only once live, and its lifecycle samples,
        // read only then, would keep the shadow's loop finding an input it never takes)
        let mut w = inputs.to_vec();
        w.extend(sh.wakers());
        terminated = rt.run_phase(&w, IDLE, |rt| body(rt, Some(sh)))?;
        if !terminated {
            let (n, same) = sh.counts();
            tracing::info!(
                "{}: took over from instance {} ({same}/{n} shadow outputs identical)",
                rt.stage.name(),
                sh.old
            );
        }
    }
    if !terminated {
        rt.run_phase(&live, IDLE, |rt| {
            if retire.check(rt)? {
                return Ok(Next::Stop); // a shadow took over
            }
            body(rt, None)
        })?;
    }
    rt.finish(0)
}

/// [`drive_phases`], and back to the normal scheduler when it fails too (the error's way out
/// closes the ports as well).
fn drive<S: Message>(
    rt: &mut Runtime,
    inputs: &[&dyn Wake],
    retire: &Retire,
    shadow: Option<&Shadow<S>>,
    body: impl FnMut(&mut Runtime, Option<&Shadow<S>>) -> Result<Next>,
) -> Result<()> {
    let r = drive_phases(rt, inputs, retire, shadow, body);
    if r.is_err() {
        rt.leave_realtime();
    }
    r
}
