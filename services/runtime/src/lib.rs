//! The stage runtime every process of the pipeline is built on.
//!
//! * a **pipeline domain**: the pipeline name becomes iceoryx2's `global.prefix`, so two
//!   pipelines on one machine never see each other ([`domain_config`], [`sweep_shm`]);
//! * **services from the topic table only**: [`Runtime::publisher`] / [`Runtime::subscriber`]
//!   take a [`Message`] type and open its topic with the table's QoS, plus an event service of
//!   the same name to wake consumers; a stale binary gets an error naming the topic and both
//!   layout versions;
//! * a **WaitSet loop** ([`Runtime::run`]) that sleeps until an input's event arrives, consumes
//!   the events and hands control to the stage, which drains its inputs fully; the plant and
//!   stages sleep on their inputs' futex **doorbells** instead ([`bell`]: the samples still
//!   travel over iceoryx2), in lockstep after a short poll when they have a CPU each, at once
//!   and under SCHED_BATCH when they share one (the recording split);
//! * the **lockstep join** ([`Pending`]): a stage with several inputs steps tick `k` only once
//!   every input the rate table says is due at `k` has arrived;
//! * **heartbeat and lifecycle** events on the lifecycle topic, **clean shutdown** on
//!   SIGINT/SIGTERM (the WaitSet returns a termination request), dead-node cleanup at start,
//!   `tracing` logs.

use anyhow::{anyhow, bail, Context, Result};
pub mod bell;
pub mod handover;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::messaging_pattern::MessagingPattern as _Mp;
use iceoryx2::service::static_config::messaging_pattern::MessagingPattern;
use iceoryx2_bb_container::string::String as _;
use ipc_types::*;
use std::cell::Cell;
use std::collections::VecDeque;
use std::time::Duration;

pub use iceoryx2;

/// How time advances.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Default)]
pub enum Clock {
    /// The plant waits for the command derived from each tick: reproducible bit for bit.
    #[default]
    Lockstep,
    /// The plant is paced by the wall clock and uses commands as they arrive.
    Realtime,
}

/// Arguments every process of a pipeline takes.
#[derive(Debug, Clone, clap::Args)]
pub struct CommonArgs {
    /// Pipeline name: the iceoryx2 domain (letters, digits and '-').
    #[arg(long, env = "QUAD_PIPELINE", default_value = "quad")]
    pub pipeline: String,
    /// Clock mode.
    #[arg(long, env = "QUAD_CLOCK", value_enum, default_value_t = Clock::Lockstep)]
    pub clock: Clock,
    /// Instance id of this process (unique per start; set by the supervisor).
    #[arg(long, env = "QUAD_INSTANCE", default_value_t = 0)]
    pub instance: u64,
}

/// Checks a pipeline name: letters, digits and '-' only, so that `<name>_` prefixes never
/// overlap between pipelines.
pub fn check_pipeline_name(name: &str) -> Result<()> {
    if name.is_empty()
        || name.len() > 40
        || !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-')
    {
        anyhow::bail!("pipeline name `{name}` must be 1–40 letters, digits or '-'");
    }
    Ok(())
}

/// The iceoryx2 prefix of a pipeline.
pub fn prefix_of(pipeline: &str) -> String {
    format!("{pipeline}_")
}

/// Where iceoryx2 keeps its management files (node and service descriptions, a few per process
/// and topic): `$QUAD_IOX_ROOT`, else `/dev/shm/quadstack-iceoryx2-<uid>/` — on tmpfs next to the
/// shared memory, one owner-only directory per user. iceoryx2's default, `/tmp/iceoryx2/`, is
/// on the disk here: its directories only ever grow (ext4), and a lockstep run spent ~50 ms
/// more starting its processes there (session 9).
pub fn iox_root() -> std::path::PathBuf {
    match std::env::var_os("QUAD_IOX_ROOT") {
        Some(r) if !r.is_empty() => r.into(),
        _ => format!("/dev/shm/quadstack-iceoryx2-{}", unsafe { libc::geteuid() }).into(),
    }
}

/// iceoryx2 configuration of a pipeline's domain: its prefix and the management root
/// ([`iox_root`], created owner-only if missing).
pub fn domain_config(pipeline: &str) -> Result<Config> {
    check_pipeline_name(pipeline)?;
    let mut config = Config::default();
    config.global.prefix = FileName::new(prefix_of(pipeline).as_bytes())
        .map_err(|e| anyhow!("invalid pipeline prefix for `{pipeline}`: {e:?}"))?;
    let root = iox_root();
    if !root.is_dir() {
        use std::os::unix::fs::DirBuilderExt;
        match std::fs::DirBuilder::new().mode(0o700).create(&root) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
            Err(e) => anyhow::bail!("cannot create iceoryx2's root {}: {e}", root.display()),
        }
    }
    // iceoryx2 joins its subdirectories to the root as a string: it must end with '/'
    let mut bytes = root.as_os_str().as_encoded_bytes().to_vec();
    if bytes.last() != Some(&b'/') {
        bytes.push(b'/');
    }
    config.global.set_root_path(
        &Path::new(&bytes).map_err(|e| anyhow!("iceoryx2 root {}: {e:?}", root.display()))?,
    );
    // dead nodes are cleaned once per process, explicitly: by `Runtime::new` right after its
    // node exists (before any service is opened: a restarted stage's dead predecessor goes
    // first) and by the launcher's `prepare_domain`. iceoryx2's own cleanups list the nodes
    // again on node creation, on every service open (28 per stage) and on node drop — each
    // node state it builds formats the whole config — and were most of a stage's start-up
    // (~60 M instructions, callgrind) and ~2 ms of its exit (session 9).
    // (`QUAD_IOX_CLEANUP=iceoryx2` keeps iceoryx2's: the bench's "before" row)
    if std::env::var("QUAD_IOX_CLEANUP").map_or(true, |v| v != "iceoryx2") {
        config.global.node.cleanup_dead_nodes_on_creation = false;
        config.global.node.cleanup_dead_nodes_on_destruction = false;
        config.global.service.cleanup_dead_nodes_on_open = false;
    }
    config
        .defaults
        .publish_subscribe
        .subscriber_expired_connection_buffer = expired_connection_buffer();
    Ok(config)
}

/// Connections of publishers that went away with samples still queued, which a subscriber
/// keeps until it has read them: iceoryx2's default is 128, and every `receive` and every
/// `has_samples` walks all of those slots plus one per possible publisher — 130 slots for a
/// topic with two publishers, ~940 instructions per `receive` call (callgrind, session 10),
/// most of a lockstep stage's receive cost. A topic has at most `max_publishers` writers alive
/// (16 on the lifecycle topic, 2 elsewhere), and our subscribers copy every sample out at once
/// (no borrows outlive a `take`), so that many expired connections at once cover every
/// publisher of a topic dying with data queued. `QUAD_IOX_EXPIRED_BUFFER` sets it (2..=1024;
/// 128 restores iceoryx2's default, for the bench's "before" row).
pub fn expired_connection_buffer() -> usize {
    let widest = ipc_types::TOPICS
        .iter()
        .map(|t| t.max_publishers)
        .max()
        .unwrap_or(2);
    std::env::var("QUAD_IOX_EXPIRED_BUFFER")
        .ok()
        .and_then(|v| v.parse::<usize>().ok())
        .map_or(widest, |n| n.clamp(2, 1024))
}

/// The entries of `dir` and its subdirectories whose names start with `prefix` (a matching
/// directory is returned, not entered).
fn prefixed_entries(dir: &std::path::Path, prefix: &str) -> Vec<std::path::PathBuf> {
    let mut found = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let p = e.path();
            if e.file_name().to_string_lossy().starts_with(prefix) {
                found.push(p);
            } else if p.is_dir() {
                stack.push(p);
            }
        }
    }
    found
}

/// Removes every shared-memory and service file a pipeline left behind (after a crash or at the
/// end of a run): in /dev/shm (iceoryx2's root among it, [`iox_root`]), in the root if it is
/// elsewhere, and in iceoryx2's default root (used before session 9). Returns the number of
/// files removed.
pub fn sweep_shm(pipeline: &str) -> usize {
    let prefix = prefix_of(pipeline);
    let root = iox_root();
    let mut dirs = vec![std::path::PathBuf::from("/dev/shm")];
    if !root.starts_with("/dev/shm") {
        dirs.push(root);
    }
    dirs.push("/tmp/iceoryx2".into());
    let mut removed = 0;
    for p in dirs.iter().flat_map(|d| prefixed_entries(d, &prefix)) {
        let r = if p.is_dir() {
            std::fs::remove_dir_all(&p)
        } else {
            std::fs::remove_file(&p)
        };
        removed += r.is_ok() as usize;
        // a node's directory (`<root>/nodes/<node id>/`) is named by its id, not the prefix:
        // remove it once its files are gone (`remove_dir` leaves a non-empty one alone)
        if let Some(parent) = p.parent() {
            if parent.parent().and_then(|g| g.file_name()) == Some("nodes".as_ref()) {
                let _ = std::fs::remove_dir(parent);
            }
        }
    }
    removed
}

/// Removes a pipeline's global management segment when it is all that is left of the pipeline
/// in /dev/shm (iceoryx2 creates it with the first node of a domain and never removes it): a
/// control client asking a pipeline that is not running must not leave a file behind. Returns
/// whether it swept.
pub fn sweep_if_only_global_mgmt(pipeline: &str) -> bool {
    let prefix = prefix_of(pipeline);
    let Ok(rd) = std::fs::read_dir("/dev/shm") else {
        return false;
    };
    let names: Vec<String> = rd
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(&prefix))
        .collect();
    if names.is_empty() || !names.iter().all(|n| n.ends_with(".global_mgmt")) {
        return false;
    }
    if alive_nodes(pipeline).unwrap_or(1) > 0 {
        return false;
    }
    sweep_shm(pipeline) > 0
}

/// Number of live nodes (processes) in a pipeline's domain.
pub fn alive_nodes(pipeline: &str) -> Result<usize> {
    let config = domain_config(pipeline)?;
    let mut n = 0;
    Node::<ipc::Service>::list(&config, |state| {
        if matches!(state, NodeState::Alive(_)) {
            n += 1;
        }
        CallbackProgression::Continue
    })
    .map_err(|e| anyhow!("listing nodes of `{pipeline}`: {e:?}"))?;
    Ok(n)
}

/// Instances of the observers (monitor, recorder) whose processes are alive in a pipeline's
/// domain, from their iceoryx2 nodes (named `<stage>-<instance>`). A killed process's node is
/// dead at once (iceoryx2's monitoring token goes with the process).
pub fn alive_observers(pipeline: &str) -> Result<Vec<u64>> {
    let config = domain_config(pipeline)?;
    let observers = [Stage::Monitor.name(), Stage::Recorder.name()];
    let mut found = Vec::new();
    Node::<ipc::Service>::list(&config, |state| {
        if let NodeState::Alive(view) = state {
            use iceoryx2::node::NodeView;
            if let Some(d) = view.details() {
                let name = d.name().as_str();
                if let Some((stage, instance)) = name.rsplit_once('-') {
                    if observers.contains(&stage) {
                        if let Ok(i) = instance.parse() {
                            found.push(i);
                        }
                    }
                }
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| anyhow!("listing nodes of `{pipeline}`: {e:?}"))?;
    Ok(found)
}

/// Prepares a pipeline's domain for a new run: when no process of it is alive, removes every
/// file a crashed run left; otherwise only the resources of dead nodes (iceoryx2's cleanup),
/// so that a client talking to the domain meanwhile is not disturbed.
pub fn prepare_domain(pipeline: &str) -> Result<()> {
    if alive_nodes(pipeline)? == 0 {
        sweep_shm(pipeline);
    } else {
        let config = domain_config(pipeline)?;
        Node::<ipc::Service>::list(&config, |state| {
            if let NodeState::Dead(view) = state {
                let _ = view.try_remove_stale_resources();
            }
            CallbackProgression::Continue
        })
        .map_err(|e| anyhow!("cleaning dead nodes of `{pipeline}`: {e:?}"))?;
    }
    Ok(())
}

/// Files a pipeline has in /dev/shm (for leak checks).
pub fn shm_files(pipeline: &str) -> Vec<String> {
    let prefix = prefix_of(pipeline);
    std::fs::read_dir("/dev/shm")
        .map(|rd| {
            rd.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with(&prefix))
                .collect()
        })
        .unwrap_or_default()
}

/// A pipeline's entries under iceoryx2's root ([`iox_root`]: node and service descriptions),
/// as paths relative to it (for leak checks).
pub fn root_files(pipeline: &str) -> Vec<String> {
    let root = iox_root();
    prefixed_entries(&root, &prefix_of(pipeline))
        .iter()
        .map(|p| p.strip_prefix(&root).unwrap_or(p).display().to_string())
        .collect()
}

/// Makes a pipeline's files in /dev/shm that this user owns owner-only (0600). iceoryx2 0.10
/// creates the domain's global management segment (`<prefix>…_node.0_10_0.global_mgmt`, the
/// node counter) with `enable_global_access(true)` hard-coded, i.e. rw-rw-rw-, and has no
/// setting for it; every other file it creates is already rw-------. Called once a node exists
/// (the segment is then initialized: iceoryx2 marks initialization by the owner-read bit, which
/// stays set), so other processes of the same user are not affected. Returns how many files
/// it changed.
pub fn restrict_shm(pipeline: &str) -> usize {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    let uid = unsafe { libc::geteuid() };
    let mut changed = 0;
    for f in shm_files(pipeline) {
        let p = std::path::Path::new("/dev/shm").join(f);
        let Ok(m) = std::fs::symlink_metadata(&p) else {
            continue;
        };
        if m.is_file() && m.uid() == uid && m.mode() & 0o077 != 0 {
            let mode = m.mode() & 0o700;
            changed += std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).is_ok()
                as usize;
        }
    }
    changed
}

/// Installs the `tracing` subscriber (RUST_LOG, default `info`), writing to stderr.
pub fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    // the recorder writes its .rrd without footer on purpose (bounded memory): rerun warns
    // about that on every run unless RUST_LOG asks for rerun's logs by name
    let asked = std::env::var("RUST_LOG").is_ok_and(|v| v.contains("re_log"));
    let filter = match "re_log_encoding=error".parse() {
        Ok(d) if !asked => filter.add_directive(d),
        _ => filter,
    };
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .try_init();
}

/// The output side of a topic: a publisher and the notifier that wakes its consumers.
pub struct Output<T: Message> {
    /// A sample loaned ahead of the next send ([`Runtime::prepare_outputs`]), or none (before
    /// the publisher: given back before the port closes).
    ready: std::rc::Rc<std::cell::RefCell<Option<Loaned<T>>>>,
    publisher: std::rc::Rc<Publisher<ipc::Service, T, ()>>,
    notifier: Notifier<ipc::Service>,
    instance: u64,
    seq: u64,
    /// A shadow instance holds its outputs instead of sending them (see [`swap`]).
    held: Option<VecDeque<T>>,
    /// After a hand-over at tick H: outputs of ticks before H are dropped (the old instance
    /// sent them; a shadow that was still behind at the hand-over steps them for its state).
    live_from: Option<u64>,
    /// The topic's doorbell (lockstep), rung after every send.
    bell: Option<(std::sync::Arc<bell::Bells>, usize)>,
    /// The due-tick bell this topic also rings, and the output whose due ticks it rings on
    /// ([`bell::DUE`]).
    due_bell: Option<(usize, &'static TopicSpec)>,
}

/// Whether outputs loan their next sample ahead where the process has time to spare
/// ([`Runtime::prepare_outputs`]: real time with anticipation, `QUAD_RT_SPIN_US`, the tuned
/// profile), unless `QUAD_LOAN_AHEAD=0` (the bench's "before" row).
fn loan_ahead() -> bool {
    env_on("QUAD_LOAN_AHEAD")
}

/// A sample of `T` loaned from its publisher, not yet written.
type Loaned<T> =
    iceoryx2::sample_mut_uninit::SampleMutUninit<ipc::Service, std::mem::MaybeUninit<T>, ()>;

/// Outputs a shadow instance keeps (more than the ticks between its step and the hand-over).
const HELD_MAX: usize = 64;

impl<T: Message> Output<T> {
    /// Stamps the header (instance, sequence), sends, and wakes the consumers. While held (a
    /// shadow instance), keeps the message instead.
    pub fn publish(&mut self, msg: T) -> Result<()> {
        if let Some(h) = self.held.as_mut() {
            if h.len() == HELD_MAX {
                h.pop_front();
            }
            h.push_back(msg);
            return Ok(());
        }
        if self.live_from.is_some_and(|f| msg.header().tick < f) {
            return Ok(());
        }
        self.send(msg)
    }

    /// From now on keep outputs instead of sending them (shadow mode).
    pub fn hold(&mut self) {
        self.held = Some(VecDeque::new());
    }

    /// Ends shadow mode at the hand-over tick: sends the kept outputs of ticks `>= from`
    /// (the old instance published everything before), drops the others, and from now on sends
    /// every output of tick `>= from` (outputs of earlier ticks, stepped after the hand-over by a
    /// shadow that was behind, are dropped). Returns how many were sent.
    pub fn release(&mut self, from: u64) -> Result<usize> {
        self.live_from = Some(from);
        let mut n = 0;
        if let Some(h) = self.held.take() {
            for m in h.into_iter().filter(|m| m.header().tick >= from) {
                self.send(m)?;
                n += 1;
            }
        }
        Ok(n)
    }

    fn send(&mut self, mut msg: T) -> Result<()> {
        self.seq += 1;
        let h = msg.header_mut();
        h.instance_id = self.instance;
        h.seq = self.seq;
        let tick = h.tick;
        // the sample loaned ahead (Runtime::prepare_outputs), or one loaned now
        let ready = self.ready.borrow_mut().take();
        let sample = match ready {
            Some(s) => s,
            None => self
                .publisher
                .loan_uninit()
                .map_err(|e| anyhow!("{}: loan failed: {e:?}", T::TOPIC.name))?,
        };
        sample
            .write_payload(msg)
            .send()
            .map_err(|e| anyhow!("{}: send failed: {e:?}", T::TOPIC.name))?;
        self.notifier
            .notify()
            .map_err(|e| anyhow!("{}: notify failed: {e:?}", T::TOPIC.name))?;
        if let Some((b, topic)) = &self.bell {
            b.ring(*topic);
            if let Some((slot, output)) = self.due_bell {
                if output.due(tick) {
                    b.ring(slot);
                }
            }
        }
        Ok(())
    }
    pub fn sent(&self) -> u64 {
        self.seq
    }
    /// Connects new subscribers now and hands them the topic's history (iceoryx2 delivers history
    /// from the publisher side, on its next send or here): a restarted consumer gets the sample
    /// its predecessor died on, even while this publisher waits for the pipeline to move.
    pub fn refresh(&self) {
        use iceoryx2::port::update_connections::UpdateConnections;
        if let Err(e) = self.publisher.update_connections() {
            tracing::debug!("{}: update_connections: {e:?}", T::TOPIC.name);
        }
    }
}

/// Something the WaitSet can wake on.
pub trait Wake {
    fn listener(&self) -> &Listener<ipc::Service>;
    /// Whether a sample is waiting, checked in shared memory without a system call (`None`:
    /// cannot tell; the loop then never spins on this input set).
    fn pending(&self) -> Option<bool> {
        None
    }
    /// Index of the input's topic in [`TOPICS`] (its doorbell), if it is one.
    fn topic(&self) -> Option<usize> {
        None
    }
    /// Whether a sample of this input can complete a step (default). A stage sleeping on
    /// doorbells is woken only by those: see [`Passive`].
    fn triggers(&self) -> bool {
        true
    }
}

/// An input that never completes a step on its own, because in lockstep its sample of a tick
/// always comes before another input's (the plant's range and flow before the attitude
/// estimate that the height/flow estimator steps on). Its doorbell does not wake the stage,
/// which saves a turn that would find the tick incomplete; it is still drained on every step,
/// and the WaitSet (real time, fallback) still wakes on it.
pub struct Passive<'a>(pub &'a dyn Wake);

impl Wake for Passive<'_> {
    fn listener(&self) -> &Listener<ipc::Service> {
        self.0.listener()
    }
    fn pending(&self) -> Option<bool> {
        self.0.pending()
    }
    fn topic(&self) -> Option<usize> {
        self.0.topic()
    }
    fn triggers(&self) -> bool {
        false
    }
}

/// A primary input that, in lockstep, wakes its stage only on the ticks where `output` is due
/// (its due-tick doorbell, [`bell::DUE`]): the stage steps every sample, but the samples of
/// the other ticks wait in its queue until then, and it takes one turn of the shared CPU in
/// `output`'s period instead of one a tick, with the same results (its outputs come only on
/// those ticks, and its consumers wait only for those). Its `pending` cannot tell a due sample
/// from another, so the loop does not spin on it. In real time (and without a due-tick bell) it
/// is the input itself: there a wake-up from a sleep is the dear part, and the controller waits
/// for heightflow's height ([`DueWait`]).
pub struct OnDueTicks<'a> {
    input: &'a dyn Wake,
    due_bell: Option<usize>,
    /// The input topic's own bell, and the output's period (for [`OnDueTicks::watch`]).
    own: usize,
    period: u64,
    /// The due-tick bell's count and the input bell's when the due-tick bell last moved.
    mark: Cell<Option<(u32, u32)>>,
    warned: Cell<bool>,
}

impl<'a> OnDueTicks<'a> {
    /// `input` (of `input_topic`) for a stage publishing `output`, in `rt`'s clock: the
    /// due-tick bell only in lockstep with doorbells (otherwise the input itself, spin and all).
    pub fn new(
        input: &'a dyn Wake,
        input_topic: &TopicSpec,
        output: &TopicSpec,
        rt: &Runtime,
    ) -> OnDueTicks<'a> {
        OnDueTicks::with_clock(input, input_topic, output, rt.clock, rt.bells().is_some())
    }

    fn with_clock(
        input: &'a dyn Wake,
        input_topic: &TopicSpec,
        output: &TopicSpec,
        clock: Clock,
        bells: bool,
    ) -> OnDueTicks<'a> {
        OnDueTicks {
            input,
            due_bell: (clock == Clock::Lockstep && bells && due_ticks_enabled())
                .then(|| bell::due_bell(input_topic, output))
                .flatten(),
            own: topic_index(input_topic),
            period: output.divider.max(1),
            mark: Cell::new(None),
            warned: Cell::new(false),
        }
    }

    /// Called on every turn: warns once when the input's publisher rings its own bell but not
    /// the due-tick one (a binary from before the due-tick bells, which leaves this stage to
    /// wake on its 20 ms timeout).
    pub fn watch(&self, rt: &Runtime) {
        let (Some(slot), Some(b)) = (self.due_bell, rt.bells()) else {
            return;
        };
        let (due, own) = (b.count(slot), b.count(self.own));
        match self.mark.get() {
            Some((d, o)) if d == due => {
                if own.wrapping_sub(o) as u64 > 4 * self.period && !self.warned.replace(true) {
                    tracing::warn!(
                        "{}: its input {} rings its doorbell but not the due-tick one (a publisher built before session 17's due-tick doorbells): this stage wakes only on its timeout, and the run slows down; rebuild that stage against the same tree, or run with QUAD_DUE_BELLS=0",
                        rt.stage.name(),
                        TOPICS[self.own].name
                    );
                }
            }
            _ => self.mark.set(Some((due, own))),
        }
    }
}

/// An on/off setting that is on unless the variable is `0`.
fn env_on(var: &str) -> bool {
    std::env::var(var).map_or(true, |v| v != "0")
}

/// `QUAD_DUE_BELLS=0`: stages wake on every sample of their primary input in lockstep (the
/// bench's "before" row of item 43).
fn due_ticks_enabled() -> bool {
    env_on("QUAD_DUE_BELLS")
}

impl Wake for OnDueTicks<'_> {
    fn listener(&self) -> &Listener<ipc::Service> {
        self.input.listener()
    }
    fn pending(&self) -> Option<bool> {
        match self.due_bell {
            Some(_) => None,
            None => self.input.pending(),
        }
    }
    fn topic(&self) -> Option<usize> {
        self.due_bell.or_else(|| self.input.topic())
    }
}

/// The input side of a topic: a subscriber and the listener of its events.
pub struct Input<T: Message> {
    subscriber: Subscriber<ipc::Service, T, ()>,
    listener: Listener<ipc::Service>,
    received: Cell<u64>,
    /// Sequence gaps seen (samples overwritten before they were read), per publisher instance.
    lost: Cell<u64>,
    last_seq: Cell<Option<(u64, u64)>>,
}

impl<T: Message> Input<T> {
    /// The next sample, if any (never blocks).
    pub fn take(&self) -> Result<Option<T>> {
        match self.subscriber.receive() {
            Ok(Some(s)) => {
                let m = *s.payload();
                self.received.set(self.received.get() + 1);
                let h = m.header();
                if let Some((inst, seq)) = self.last_seq.get() {
                    if inst == h.instance_id && h.seq > seq + 1 {
                        self.lost.set(self.lost.get() + h.seq - seq - 1);
                    }
                }
                self.last_seq.set(Some((h.instance_id, h.seq)));
                Ok(Some(m))
            }
            Ok(None) => Ok(None),
            Err(e) => Err(anyhow!("{}: receive failed: {e:?}", T::TOPIC.name)),
        }
    }
    /// Drains every waiting sample into `q`.
    pub fn drain_into(&self, q: &mut Pending<T>) -> Result<usize> {
        let mut n = 0;
        while let Some(m) = self.take()? {
            if q.push(m) {
                n += 1;
            }
        }
        Ok(n)
    }
    pub fn received(&self) -> u64 {
        self.received.get()
    }
    /// Samples lost to overwriting (sequence gaps of one publisher instance).
    pub fn lost(&self) -> u64 {
        self.lost.get()
    }
}

impl<T: Message> Wake for Input<T> {
    fn listener(&self) -> &Listener<ipc::Service> {
        &self.listener
    }
    fn pending(&self) -> Option<bool> {
        Some(self.subscriber.has_samples().unwrap_or(false))
    }
    fn topic(&self) -> Option<usize> {
        Some(topic_index(T::TOPIC))
    }
}

/// The processes that watch the pipeline (monitor, recorder, supervisor) rather than fly it: they
/// wake in batches, never run under SCHED_FIFO and are pinned with the observers.
fn is_observer(stage: Stage) -> bool {
    matches!(stage, Stage::Monitor | Stage::Recorder | Stage::Supervisor)
}

/// How long the WaitSet loop polls its inputs (yielding the CPU between polls) before it
/// blocks: `QUAD_SPIN_US`, by default [`SPIN_LOCKSTEP_US`] in lockstep (for a stage with
/// doorbells on the stages' shared CPU: 0, or with `QUAD_HANDOVER=yield` [`SPIN_LOCKSTEP_US`];
/// by default such a stage follows the plant's measurement instead, [`Runtime::follows_handover`])
/// and 0 in real time.
/// While a consumer finds its input by polling, it leaves the event pending, so the producer's
/// `notify` costs no system call and nobody sleeps or is woken.
pub fn spin_budget_ns(clock: Clock, stage: Stage, doorbells: bool) -> u64 {
    let observer = is_observer(stage);
    let default = match clock {
        // sharing one CPU, a stage that polls takes the CPU from the one its input comes from,
        // and with doorbells the woken consumer runs next instead; but where a shared-memory
        // futex wait and wake cost more than a switch by sched_yield, yielding is faster
        // ([`handover`])
        Clock::Lockstep if !observer && stages_share_a_cpu() && doorbells => {
            match handover::fixed() {
                Ok(Some(handover::Handover::Yield)) => SPIN_LOCKSTEP_US,
                _ => 0,
            }
        }
        Clock::Lockstep => SPIN_LOCKSTEP_US,
        _ => 0,
    };
    let var = if observer {
        "QUAD_SPIN_OBSERVER_US"
    } else {
        "QUAD_SPIN_US"
    };
    std::env::var(var)
        .ok()
        .and_then(|v| v.parse::<u64>().ok())
        .unwrap_or(default)
        * 1000
}

/// The longest a stage sleeps on its doorbells before it looks at its inputs anyway: in
/// lockstep 20 ms, in real time 5 ms (2.5 ticks), so that the input of a publisher that does
/// not ring is at most that late instead of stalling the stage.
fn bell_sleep_max(clock: Clock) -> Duration {
    match clock {
        Clock::Lockstep => Duration::from_millis(20),
        _ => Duration::from_millis(5),
    }
}

/// Whether the plant and stages are pinned to one CPU (`QUAD_PIN_STAGES`).
fn stages_share_a_cpu() -> bool {
    std::env::var("QUAD_PIN_STAGES").is_ok_and(|v| v.parse::<i32>().is_ok_and(|c| c >= 0))
}

/// Doorbells are on unless `QUAD_BELLS=0`.
pub fn bells_enabled() -> bool {
    env_on("QUAD_BELLS")
}

/// Doorbells in real time too, unless `QUAD_RT_BELLS=0` (the bench's "before" row). A hop
/// through the WaitSet is a datagram, an `epoll_wait` and a `recvfrom`; through a doorbell one
/// `futex` wake: real-time sensor→actuator p50 ~165 vs ~220 µs and p99 ~540 vs ~790 µs on the
/// AMD EPYC host (default profile, recorder on, medians of 6 + 6 interleaved runs, session 14;
/// BENCHMARKS.md item 39).
fn rt_bells_enabled() -> bool {
    env_on("QUAD_RT_BELLS")
}

/// The pipeline's doorbells, if enabled and the kernel has them.
fn open_bells(pipeline: &str, clock: Clock) -> Option<std::sync::Arc<bell::Bells>> {
    if !bells_enabled() || (clock != Clock::Lockstep && !rt_bells_enabled()) {
        return None;
    }
    match bell::Bells::open(pipeline) {
        Ok(b) => Some(std::sync::Arc::new(b)),
        Err(e) => {
            tracing::debug!("no doorbells ({e:#}): waiting in the WaitSet");
            None
        }
    }
}

/// Placement of the calling thread, from the environment (all optional), when the process
/// starts: `QUAD_PIN_STAGES=CPU` / `QUAD_PIN_OBSERVERS=CPU` pin the plant and stages / the
/// monitor and recorder to one CPU; lockstep stages with doorbells that share a CPU run under
/// SCHED_BATCH. Real-time priority comes later, in [`go_realtime`].
fn tune_thread(stage: Stage, clock: Clock, doorbells: bool) {
    let observer = is_observer(stage);
    if let Some(cpu) = pinned_cpu(stage).filter(|c| (0..1024).contains(c)) {
        if !set_affinity(&[cpu as usize]) {
            tracing::warn!("{}: cannot pin to CPU {cpu}", stage.name());
        }
    }
    if clock == Clock::Lockstep && !observer && stages_share_a_cpu() && doorbells {
        // a woken SCHED_BATCH task does not preempt the one that woke it: the producer
        // finishes its turn and sleeps, then the consumer runs (one switch per hop, not two)
        let param = libc::sched_param { sched_priority: 0 };
        if unsafe { libc::sched_setscheduler(0, libc::SCHED_BATCH, &param) } != 0 {
            tracing::debug!("{}: cannot set SCHED_BATCH", stage.name());
        }
    }
    if clock == Clock::Realtime {
        // absolute sleeps (pacing, anticipation) wake on time, not up to 50 µs late
        unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong) };
    }
}

/// `QUAD_PIN_STAGES` / `QUAD_PIN_OBSERVERS`: the CPU the user placed this process on (any
/// number: one out of range pins nothing, and still keeps the chain's placement off).
fn pinned_cpu(stage: Stage) -> Option<i32> {
    let var = if is_observer(stage) {
        "QUAD_PIN_OBSERVERS"
    } else {
        "QUAD_PIN_STAGES"
    };
    std::env::var(var).ok().and_then(|v| v.parse::<i32>().ok())
}

/// Real-time priority of the calling thread, taken when its loop starts rather than when the
/// process does (RELIABILITY finding 22: a stage started in flight, a hot swap's shadow or a
/// restart, opened its topics under SCHED_FIFO on a chain CPU and held that CPU from the
/// chain for 4–6 ticks): `QUAD_RT_PRIORITY=N` (1–99) runs the plant and stages under
/// SCHED_FIFO in real time (needs CAP_SYS_NICE; the kernel's RT throttling still applies), and
/// then `QUAD_RT_PIN=chain` ([`rt_pin_chain`]) deals them over the CPUs unless
/// `QUAD_PIN_STAGES` placed them (`QUAD_PIN=off`, the launcher's lockstep split, does not turn
/// it off).
/// Whether SCHED_FIFO was taken.
fn go_realtime(stage: Stage, clock: Clock) -> bool {
    if clock != Clock::Realtime || is_observer(stage) || !set_rt_priority(stage) {
        return false;
    }
    if pinned_cpu(stage).is_some() {
        return true;
    }
    let chain = rt_pin_chain()
        .map_err(|e| tracing::warn!("{}: {e:#}: not pinned", stage.name()))
        .unwrap_or(false);
    if let Some(cpu) = chain.then(|| chain_cpu(stage, &allowed_cpus())).flatten() {
        if !set_affinity(&[cpu as usize]) {
            tracing::warn!("{}: cannot pin to CPU {cpu}", stage.name());
        }
    }
    true
}

/// Back to the normal scheduler once the loop is over, before the process closes its ports
/// (RELIABILITY finding 22: an instance retiring in flight, a hot swap's old one, tore its
/// node down under SCHED_FIFO on a chain CPU and cost the chain a tick).
fn leave_realtime(stage: Stage) {
    let param = libc::sched_param { sched_priority: 0 };
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) } != 0 {
        tracing::debug!(
            "{}: cannot leave SCHED_FIFO: {}",
            stage.name(),
            std::io::Error::last_os_error()
        );
    }
}

/// Restricts the calling thread to `cpus`; whether the kernel took it.
fn set_affinity(cpus: &[usize]) -> bool {
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for c in cpus.iter().filter(|c| **c < libc::CPU_SETSIZE as usize) {
            libc::CPU_SET(*c, &mut set);
        }
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) == 0
    }
}

/// `QUAD_RT_PRIORITY=N` (1–99): SCHED_FIFO at priority N for the calling thread. Whether it
/// was set (a warning when it could not be: no CAP_SYS_NICE).
fn set_rt_priority(stage: Stage) -> bool {
    let Some(prio) = std::env::var("QUAD_RT_PRIORITY")
        .ok()
        .and_then(|v| v.parse::<i32>().ok())
        .filter(|p| (1..=99).contains(p))
    else {
        return false;
    };
    let param = libc::sched_param {
        sched_priority: prio,
    };
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
        tracing::warn!(
            "{}: cannot set SCHED_FIFO priority {prio}: {}",
            stage.name(),
            std::io::Error::last_os_error()
        );
        return false;
    }
    true
}

/// `QUAD_RT_PIN=chain` (the tuned real-time profile, [`RT_TUNED`]): each process of the control
/// chain pins itself to a CPU by its place in the chain ([`chain_cpu`]). With every stage
/// polling for its input (anticipation), the processes that share a CPU take turns at each
/// `sched_yield`, and a stage whose input has come waits for the others' turns; with the chain
/// laid over the CPUs in turn, most hops go to a process polling on the other CPU. Real-time
/// sensor→actuator p50 / p99 66–72 / 126–164 µs left to the kernel's placement, 45–62 / 86–119
/// µs so (AMD EPYC, 2 vCPUs, 3 + 3 interleaved runs, session 16). Not in the default profile:
/// there the stages sleep, and a wake-up goes faster to whichever CPU is idle (p50 130–137 µs
/// free, 151–177 pinned). Only under SCHED_FIFO (`QUAD_RT_PRIORITY`, which needs root): the
/// gain was measured there, where a polling stage's turn ends only at its `sched_yield`. Any
/// other value than `chain` or `off` is an error (the launcher refuses it before anything
/// starts; a stage started by hand warns and does not pin).
pub fn rt_pin_chain() -> Result<bool> {
    match std::env::var("QUAD_RT_PIN").as_deref() {
        Ok("chain") => Ok(true),
        Ok("off") | Err(_) => Ok(false),
        Ok(v) => bail!("QUAD_RT_PIN=`{v}`: expected chain or off"),
    }
}

/// The CPU of a control-chain process in `cpus` (the CPUs it may run on): the chain's order
/// (plant, sensors, attitude, heightflow, controller, mixer: `Stage`'s numbering) dealt over
/// them in turn, so that on 2 CPUs each stage's consumer is on the other CPU (one hop of the
/// chain's five in a tick without heights, attitude → controller, stays). None for an
/// observer, or with fewer than 2 CPUs.
pub fn chain_cpu(stage: Stage, cpus: &[usize]) -> Option<i32> {
    if is_observer(stage) || cpus.len() < 2 {
        return None;
    }
    Some(cpus[stage as usize % cpus.len()] as i32)
}

/// The CPUs this process may run on (its affinity mask).
pub fn allowed_cpus() -> Vec<usize> {
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            return vec![];
        }
        (0..libc::CPU_SETSIZE as usize)
            .filter(|c| libc::CPU_ISSET(*c, &set))
            .collect()
    }
}

/// Real time: how long before its next input is due ([`Schedule`]) a stage stops
/// sleeping and polls for it, and how long after it keeps polling before it blocks in the
/// WaitSet (`QUAD_RT_SPIN_US`, default 0: off). The wake-up of a sleeping process (tens of µs
/// on a VM, more under load) then happens before the data arrives instead of after it.
pub fn anticipation_ns(clock: Clock) -> u64 {
    realtime_us_setting(clock, "QUAD_RT_SPIN_US", 0)
}

/// A real-time setting in µs from the environment (`default` when unset or not a number, at
/// most 1000 µs), in ns; 0 in lockstep.
fn realtime_us_setting(clock: Clock, var: &str, default: u64) -> u64 {
    match clock {
        Clock::Lockstep => 0,
        Clock::Realtime => {
            std::env::var(var)
                .ok()
                .and_then(|v| v.parse::<u64>().ok())
                .unwrap_or(default)
                .min(1000)
                * 1000
        }
    }
}

/// The real-time tuning profile (`flightctl run --realtime --tuned`, the bench's "tuned" rows):
/// each variable is applied only where the environment does not set it already.
/// * `QUAD_RT_SPIN_US=400`: [`anticipation_ns`]; 400 µs because a timed sleep on the reference VM
///   wakes 30–200 µs late (p50–p99, with the CPU latency request; 50–270 µs without): with 100–
///   150 µs one tick in ~50 overran the anticipation and paid a full wake-up (p99 400–1600 µs),
///   with 250 p99 was 210–230 µs, with 400 110–125 µs.
/// * `QUAD_RT_PRIORITY=10`: SCHED_FIFO for the plant and stages (see [`go_realtime`]).
/// * `QUAD_RT_CPU_LATENCY_US=0`: [`CpuLatencyRequest`].
/// * `QUAD_RT_PIN=chain`: [`rt_pin_chain`].
pub const RT_TUNED: &[(&str, &str)] = &[
    ("QUAD_RT_SPIN_US", "400"),
    ("QUAD_RT_PRIORITY", "10"),
    ("QUAD_RT_CPU_LATENCY_US", "0"),
    ("QUAD_RT_PIN", "chain"),
];

/// A PM QoS request for a CPU wake-up latency (`/dev/cpu_dma_latency`), held while the value
/// lives; the kernel drops it when the file closes (also when the process dies).
/// `QUAD_RT_CPU_LATENCY_US=0` keeps idle CPUs polling instead of halting: on the reference VM
/// (cpuidle driver `haltpoll`) a halted vCPU takes ~20 µs to wake, which every iceoryx2 event
/// and every timed sleep pays — raw event ping-pong p50 23.8 → 4.8 µs, timed-sleep overshoot
/// p50 51 → 28 µs. It costs power (idle CPUs spin), so it is opt-in, for real time only, and
/// needs write access to the device (root); without it a warning says so and the run goes on.
pub struct CpuLatencyRequest {
    _file: std::fs::File,
    pub us: i32,
}

impl CpuLatencyRequest {
    pub const DEVICE: &'static str = "/dev/cpu_dma_latency";

    /// The request asked for by `QUAD_RT_CPU_LATENCY_US` in real time (`None` otherwise, or when
    /// the device cannot be written: logged).
    pub fn from_env(clock: Clock) -> Option<CpuLatencyRequest> {
        if clock != Clock::Realtime {
            return None;
        }
        let v = std::env::var("QUAD_RT_CPU_LATENCY_US").ok()?;
        let us = match Self::parse(&v) {
            Some(us) => us,
            None => {
                tracing::warn!(
                    "QUAD_RT_CPU_LATENCY_US=`{v}` is not a latency in µs (0 or more): ignored"
                );
                return None;
            }
        };
        match Self::request(us) {
            Ok(r) => {
                tracing::info!("CPU latency request: {us} µs ({})", Self::DEVICE);
                Some(r)
            }
            Err(e) => {
                tracing::warn!(
                    "cannot request a CPU latency of {us} µs from {}: {e} (needs root); \
                     real-time wake-ups stay slow",
                    Self::DEVICE
                );
                None
            }
        }
    }

    /// A latency in whole µs, 0 or more (the device takes an `i32`).
    pub fn parse(v: &str) -> Option<i32> {
        v.trim().parse::<i32>().ok().filter(|us| *us >= 0)
    }

    pub fn request(us: i32) -> std::io::Result<CpuLatencyRequest> {
        use std::io::Write;
        let mut f = std::fs::OpenOptions::new().write(true).open(Self::DEVICE)?;
        f.write_all(&us.to_ne_bytes())?;
        Ok(CpuLatencyRequest { _file: f, us })
    }
}

/// Default spin before blocking in lockstep, µs.
pub const SPIN_LOCKSTEP_US: u64 = 50;

/// Real time: when a stage's primary input of a tick is due, from the plant's schedule rather
/// than from the last arrival. The plant publishes tick k at t0 + k·TICK (absolute sleeps), and
/// the chain can only add delay, so the smallest `arrival − tick·TICK` seen is when an on-time
/// sample arrives. Predicting from the last arrival instead (session 6) made one late sample
/// (a stall upstream) shift every later wake-up: the stage slept through the next arrivals and
/// walked back ~1 ms a tick, turning a stall of one tick into 5–8 ticks over 250 µs. The minimum
/// is taken over the current and the previous [`Schedule::EPOCH`] observations, so that a
/// schedule that moved later (a restarted plant) is followed within two epochs; one that moved
/// earlier is followed at once.
#[derive(Debug, Default, Clone)]
pub struct Schedule {
    /// min(arrival − tick·TICK) of the previous epoch and of this one so far
    base: Option<i128>,
    epoch_min: Option<i128>,
    epoch_n: u32,
}

impl Schedule {
    pub const EPOCH: u32 = 64;

    /// The primary input of `tick` arrived at `at_ns` (found then; later than its arrival when
    /// found late, which the minimum ignores).
    pub fn observe(&mut self, at_ns: u64, tick: u64) {
        let off = at_ns as i128 - tick as i128 * TICK_NS as i128;
        let min = |a: Option<i128>| Some(a.map_or(off, |m| m.min(off)));
        self.epoch_min = min(self.epoch_min);
        self.base = min(self.base);
        self.epoch_n += 1;
        if self.epoch_n == Self::EPOCH {
            self.base = self.epoch_min.take();
            self.epoch_n = 0;
        }
    }

    /// When the primary input of `tick` is due (none before the first observation).
    pub fn due(&self, tick: u64) -> Option<u64> {
        self.base
            .map(|b| (b + tick as i128 * TICK_NS as i128).max(0) as u64)
    }
}

/// Polls `inputs` for up to `budget_ns`, yielding between polls; true once one has a sample.
fn spin_for_input(inputs: &[&dyn Wake], budget_ns: u64) -> bool {
    if budget_ns == 0 {
        return false;
    }
    let t0 = pacing::now_ns();
    loop {
        for i in inputs {
            match i.pending() {
                Some(true) => return true,
                Some(false) => {}
                None => return false,
            }
        }
        let before = pacing::now_ns();
        if before - t0 > budget_ns {
            return false;
        }
        std::thread::yield_now();
        if pacing::now_ns() - before > YIELD_CONTENDED_NS {
            // another process held the CPU for a while: the machine is oversubscribed, and
            // polling would only take CPU time from it; block instead
            return false;
        }
    }
}

/// A yield that takes longer than this means other work was waiting for the CPU.
const YIELD_CONTENDED_NS: u64 = 250_000;

/// Samples of one input waiting to be joined with others by tick.
pub struct Pending<T: Message> {
    q: VecDeque<T>,
    /// The newest tick taken out: a sample of this tick or older is a repeat (two writers in a
    /// hand-over, or history re-delivered by a restarted publisher) and is dropped.
    taken: Option<u64>,
    repeats: u64,
}

impl<T: Message> Default for Pending<T> {
    fn default() -> Self {
        Pending {
            q: VecDeque::new(),
            taken: None,
            repeats: 0,
        }
    }
}

impl<T: Message> Pending<T> {
    /// Queues a sample in tick order. A sample of a tick already queued or already taken out is
    /// a repeat and is dropped: a stage must never step a tick twice (a repeated primary sample
    /// would wait forever for a secondary sample already consumed). Samples of two writers (the
    /// old and the new instance around a hand-over) may arrive out of order: they are sorted
    /// in. Returns whether the sample was kept.
    pub fn push(&mut self, m: T) -> bool {
        let t = m.header().tick;
        if self.taken.is_some_and(|n| t <= n) {
            self.repeats += 1;
            return false;
        }
        // almost always the newest: found at the back
        let at = self
            .q
            .iter()
            .rposition(|x| x.header().tick <= t)
            .map_or(0, |i| i + 1);
        if at > 0 && self.q[at - 1].header().tick == t {
            self.repeats += 1;
            return false;
        }
        self.q.insert(at, m);
        true
    }
    /// Samples dropped as repeats.
    pub fn repeats(&self) -> u64 {
        self.repeats
    }
    pub fn front_tick(&self) -> Option<u64> {
        self.q.front().map(|m| m.header().tick)
    }
    /// The newest queued tick.
    pub fn back_tick(&self) -> Option<u64> {
        self.q.back().map(|m| m.header().tick)
    }
    /// The newest tick received: queued, or already taken out.
    pub fn newest_tick(&self) -> Option<u64> {
        self.back_tick().max(self.taken)
    }
    pub fn pop(&mut self) -> Option<T> {
        let m = self.q.pop_front()?;
        self.taken = Some(m.header().tick);
        Some(m)
    }
    pub fn is_empty(&self) -> bool {
        self.q.is_empty()
    }
    /// Removes every sample up to `tick` and returns the newest of them.
    pub fn newest_upto(&mut self, tick: u64) -> Option<T> {
        let mut best = None;
        while self.front_tick().is_some_and(|t| t <= tick) {
            best = self.pop();
        }
        best
    }
    /// Drops samples older than `tick`.
    pub fn drop_before(&mut self, tick: u64) {
        while self.front_tick().is_some_and(|t| t < tick) {
            self.pop();
        }
    }
    /// For a secondary input at tick `tick` of the primary:
    /// `Ready(Some)` — the sample of that tick; `Ready(None)` — not due (or, in real time, not
    /// there: use none); `Wait` — due in lockstep but not arrived yet.
    pub fn join(&mut self, tick: u64, clock: Clock) -> Join<T> {
        let due = T::TOPIC.due(tick);
        match clock {
            Clock::Lockstep => {
                self.drop_before(tick);
                match self.front_tick() {
                    Some(t) if t == tick => Join::Ready(self.pop()),
                    _ if !due => Join::Ready(None),
                    _ => Join::Wait,
                }
            }
            // the newest sample not after `tick`
            Clock::Realtime => Join::Ready(self.newest_upto(tick)),
        }
    }
}

pub enum Join<T> {
    Ready(Option<T>),
    Wait,
}

/// `QUAD_DUE_WAIT_US` (default 200, at most 1000; 0: off): how long, in real time, a stage
/// waits for a secondary input's sample of a tick on which one is due ([`DueWait`]).
pub fn due_wait_ns(clock: Clock) -> u64 {
    realtime_us_setting(clock, "QUAD_DUE_WAIT_US", 200)
}

/// Real time: a short wait for a secondary input whose producer runs beside the stage on the
/// same upstream sample (the controller's height: heightflow steps on the attitude estimate
/// the controller steps on), so that a step finds the sample of its tick as lockstep's join
/// does, instead of whichever the race left (RELIABILITY finding 24: the height of a due tick
/// was not there yet on 53–56 % of the controller's height ticks). Bounded: after a wait that
/// ran out (the producer is gone or behind), it does not wait again until the producer has
/// sent something newer. Lockstep's join waits by itself: there this does nothing.
pub struct DueWait {
    budget_ns: u64,
    /// The newest tick received when a wait last ran out: no waiting until a newer one comes.
    gave_up_at: Option<Option<u64>>,
    waits: u64,
    ran_out: u64,
}

/// How long [`DueWait`] polls before it sleeps on the input's doorbell: a producer stepping on
/// the other CPU is done within it; one that was asleep or shares our CPU gets it meanwhile.
const DUE_SPIN_NS: u64 = 30_000;

impl DueWait {
    pub fn new(clock: Clock) -> DueWait {
        DueWait::with_budget(due_wait_ns(clock))
    }

    pub fn with_budget(budget_ns: u64) -> DueWait {
        DueWait {
            budget_ns,
            gave_up_at: None,
            waits: 0,
            ran_out: 0,
        }
    }

    /// Before the join of `tick`: if `input`'s sample of `tick` is due and not yet in `q`,
    /// drains `input` into `q` until it comes or the budget runs out: polling for
    /// [`DUE_SPIN_NS`], then asleep on the input's doorbell (`rt`'s, if it has them).
    pub fn wait<T: Message>(
        &mut self,
        rt: &Runtime,
        input: &Input<T>,
        q: &mut Pending<T>,
        tick: u64,
    ) -> Result<()> {
        let has = |q: &Pending<T>| q.back_tick().is_some_and(|b| b >= tick);
        if self.budget_ns == 0 || !T::TOPIC.due(tick) {
            return Ok(());
        }
        if let Some(at) = self.gave_up_at {
            input.drain_into(q)?;
            if !has(q) && q.newest_tick() <= at {
                return Ok(()); // nothing newer since the last wait ran out
            }
            self.gave_up_at = None;
        }
        if has(q) {
            return Ok(());
        }
        self.waits += 1;
        let start = pacing::now_ns();
        let (spin_until, until) = (
            start + DUE_SPIN_NS.min(self.budget_ns),
            start + self.budget_ns,
        );
        let topic = [topic_index(T::TOPIC)];
        let bells = rt.bells().filter(|_| !is_observer(rt.stage));
        loop {
            // (the doorbell's count before the drain: no lost wake-up, see `bell`)
            let since = bells.map(|b| b.snapshot(&topic));
            if input.pending() == Some(true) {
                input.drain_into(q)?;
                if has(q) {
                    return Ok(());
                }
            }
            let now = pacing::now_ns();
            if now >= until {
                self.ran_out += 1;
                self.gave_up_at = Some(q.newest_tick());
                return Ok(());
            }
            match (bells, &since) {
                (Some(b), Some(since)) if now >= spin_until => {
                    let _ = b.wait_since(&topic, since, until - now);
                }
                // (the producer may share this CPU)
                _ => std::thread::yield_now(),
            }
        }
    }

    /// (waits begun, waits that ran out) so far.
    pub fn counts(&self) -> (u64, u64) {
        (self.waits, self.ran_out)
    }
}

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
    lifecycle: Option<Output<StageStatus>>,
    steps: u64,
    rejected: u64,
    last_tick: u64,
    last_beat: Option<u64>,
    /// The pipeline's doorbells ([`bell`]; `QUAD_BELLS=0`: none; `QUAD_RT_BELLS=0`: none in
    /// real time).
    bells: Option<std::sync::Arc<bell::Bells>>,
    /// Loans a sample ahead for one of this process's outputs; false once the output is gone.
    prepares: std::cell::RefCell<Vec<Box<dyn Fn() -> bool>>>,
    /// [`loan_ahead`], read once.
    loan_ahead: bool,
    /// Whether [`go_realtime`] is still to come (at the first loop's start).
    realtime_due: bool,
    /// Whether this thread is under SCHED_FIFO ([`go_realtime`] took it).
    fifo: bool,
}

impl Runtime {
    /// Creates the node in the pipeline's domain (cleaning dead nodes first).
    pub fn new(stage: Stage, args: &CommonArgs) -> Result<Runtime> {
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
        let bells = open_bells(&args.pipeline, args.clock);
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
            loan_ahead: loan_ahead(),
            realtime_due: true,
            fifo: false,
        };
        rt.lifecycle = Some(rt.publisher::<StageStatus>()?);
        Ok(rt)
    }

    fn open_pubsub<T: Message>(
        &self,
    ) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>>
    {
        let spec = T::TOPIC;
        let name: ServiceName = spec
            .name
            .try_into()
            .map_err(|e| anyhow!("service name {}: {e:?}", spec.name))?;
        self.node
            .service_builder(&name)
            .publish_subscribe::<T>()
            .history_size(spec.history)
            .subscriber_max_buffer_size(spec.max_buffer)
            .max_publishers(spec.max_publishers)
            .max_subscribers(spec.max_subscribers)
            .max_nodes(spec.max_nodes)
            .open_or_create()
            .map_err(|e| {
                use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError as E;
                use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError as O;
                match e {
                    E::PublishSubscribeOpenError(O::IncompatibleTypes) => {
                        let theirs = existing_type_name(&self.config, spec.name)
                            .unwrap_or_else(|| "an unknown type".into());
                        anyhow!(
                            "topic {}: message version mismatch: this binary was built with {} but the \
                             running pipeline `{}` uses {theirs}; rebuild this stage against the same ipc-types",
                            spec.name,
                            T::versioned_name(),
                            self.pipeline
                        )
                    }
                    // the topic's QoS (ipc-types' TopicSpec) differs from the running pipeline's
                    E::PublishSubscribeOpenError(
                        q @ (O::DoesNotSupportRequestedMinBufferSize
                        | O::DoesNotSupportRequestedMinHistorySize
                        | O::DoesNotSupportRequestedAmountOfPublishers
                        | O::DoesNotSupportRequestedAmountOfSubscribers
                        | O::DoesNotSupportRequestedAmountOfNodes),
                    ) => anyhow!(
                        "topic {}: QoS mismatch ({q:?}): this binary asks for buffer {}, history {}, \
                         {} publishers, {} subscribers, {} nodes, which the running pipeline `{}` \
                         was not created with; rebuild this stage against the same ipc-types",
                        spec.name,
                        spec.max_buffer,
                        spec.history,
                        spec.max_publishers,
                        spec.max_subscribers,
                        spec.max_nodes,
                        self.pipeline
                    ),
                    e => anyhow!("topic {}: cannot open: {e:?}", spec.name),
                }
            })
    }

    fn open_event(
        &self,
        topic: &TopicSpec,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>> {
        let name: ServiceName = topic
            .name
            .try_into()
            .map_err(|e| anyhow!("service name {}: {e:?}", topic.name))?;
        self.node
            .service_builder(&name)
            .event()
            // only event id 0 is used; a listener's wait swaps every id's counter up to this
            // maximum (iceoryx2's default 255: 256 atomic swaps, ~15 % of a stage's CPU)
            .event_id_max_value(0)
            .max_notifiers(topic.max_publishers + 2)
            .max_listeners(topic.max_subscribers + 2)
            .max_nodes(topic.max_nodes + 4)
            .open_or_create()
            .map_err(|e| anyhow!("event {}: cannot open: {e:?}", topic.name))
    }

    /// Opens `T`'s topic for writing.
    pub fn publisher<T: Message>(&self) -> Result<Output<T>> {
        let svc = self.open_pubsub::<T>()?;
        let publisher = svc
            .publisher_builder()
            .create()
            .map_err(|e| anyhow!("{}: cannot create publisher: {e:?}", T::TOPIC.name))?;
        let notifier = self
            .open_event(T::TOPIC)?
            .notifier_builder()
            .create()
            .map_err(|e| anyhow!("{}: cannot create notifier: {e:?}", T::TOPIC.name))?;
        let publisher = std::rc::Rc::new(publisher);
        let ready = std::rc::Rc::new(std::cell::RefCell::new(None));
        let (p, r) = (
            std::rc::Rc::downgrade(&publisher),
            std::rc::Rc::downgrade(&ready),
        );
        self.prepares.borrow_mut().push(Box::new(move || {
            let (Some(p), Some(r)) = (p.upgrade(), r.upgrade()) else {
                return false;
            };
            let mut r = r.borrow_mut();
            if r.is_none() {
                // (a failed loan is left to the send, which reports it)
                *r = p.loan_uninit().ok();
            }
            true
        }));
        Ok(Output {
            ready,
            publisher,
            notifier,
            instance: self.instance,
            seq: 0,
            held: None,
            live_from: None,
            bell: self.bells.clone().map(|b| (b, topic_index(T::TOPIC))),
            // (lockstep only: in real time no one sleeps on them)
            due_bell: bell::due_of(topic_index(T::TOPIC)).filter(|_| self.clock == Clock::Lockstep),
        })
    }

    /// Opens `T`'s topic for reading with a buffer of `buffer` samples (observers need more than
    /// [`OBSERVER_WINDOW`]); `history` asks for that many past samples on connection.
    pub fn subscriber<T: Message>(&self, buffer: usize, history: usize) -> Result<Input<T>> {
        let svc = self.open_pubsub::<T>()?;
        let subscriber = svc
            .subscriber_builder()
            .buffer_size(buffer.min(T::TOPIC.max_buffer))
            .history_request(history.min(T::TOPIC.history))
            .create()
            .map_err(|e| anyhow!("{}: cannot create subscriber: {e:?}", T::TOPIC.name))?;
        let listener = self
            .open_event(T::TOPIC)?
            .listener_builder()
            .create()
            .map_err(|e| anyhow!("{}: cannot create listener: {e:?}", T::TOPIC.name))?;
        Ok(Input {
            subscriber,
            listener,
            received: Cell::new(0),
            lost: Cell::new(0),
            last_seq: Cell::new(None),
        })
    }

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

    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Sets the tick stamped on lifecycle events (the supervisor follows the plant's time).
    pub fn set_tick(&mut self, tick: u64) {
        self.last_tick = tick;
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

    /// Takes the real-time priority (and the chain's CPU) that `QUAD_RT_PRIORITY` and
    /// `QUAD_RT_PIN` ask for, once, as the process's loop starts ([`go_realtime`]): after its
    /// topics are open, so that a stage started in flight opens them beside the chain instead
    /// of ahead of it. [`Runtime::run_phase`] calls it; a loop of its own (the real-time plant)
    /// calls it before its first tick.
    pub fn enter_realtime(&mut self) {
        if std::mem::take(&mut self.realtime_due) {
            self.fifo = go_realtime(self.stage, self.clock);
        }
    }

    /// Back to the normal scheduler once the loop is over, before the ports close
    /// ([`leave_realtime`]): [`Runtime::finish`] calls it; a process that ends otherwise (the
    /// real-time plant, a loop that failed) calls it itself. Nothing if it never took SCHED_FIFO.
    pub fn leave_realtime(&mut self) {
        if std::mem::take(&mut self.fifo) {
            leave_realtime(self.stage);
        }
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
                // with QUAD_BELLS=0, a binary from before the doorbells) slows the chain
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
                        "{}: an input arrived without ringing its doorbell (a publisher started with QUAD_BELLS=0 or QUAD_RT_BELLS=0, or built before the doorbells): its samples are read up to {} ms late",
                        self.stage.name(),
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
            && std::env::var_os("QUAD_SPIN_US").is_none()
            && match handover::fixed() {
                Ok(f) => f.is_none(),
                Err(e) => {
                    tracing::warn!("{e:#}: following the plant's measurement");
                    true
                }
            }
    }

    /// Loans a sample ahead for every output of this process that has none ready, so that the
    /// next send skips the loan: for times when the process would only wait (real time: after
    /// the anticipation's sleep, well before the input is due). A loan reclaims the samples its
    /// subscribers released and allocates from the publisher's pool, shared memory the other
    /// processes wrote since the last tick: ~2 µs a topic in real time on the AMD EPYC host,
    /// 0.4 µs in lockstep, where it stays in the send (the CPU has no idle time to move it to).
    pub fn prepare_outputs(&self) {
        if !self.loan_ahead {
            return;
        }
        self.prepares.borrow_mut().retain(|prepare| prepare());
    }

    /// The pipeline's doorbells, if this process uses them.
    pub fn bells(&self) -> Option<&bell::Bells> {
        self.bells.as_deref()
    }

    /// The tick of the last step (0 before the first).
    pub fn last_tick(&self) -> u64 {
        self.last_tick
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

use iceoryx2::waitset::WaitSetRunResult;

/// The payload type name of an existing publish-subscribe service, if there is one.
pub fn existing_type_name(config: &Config, service: &str) -> Option<String> {
    let mut found = None;
    let _ = ipc::Service::list(config, |details| {
        if details.static_details.name().as_str() == service {
            if let MessagingPattern::PublishSubscribe(ps) =
                details.static_details.messaging_pattern()
            {
                found = Some(
                    ps.message_type_details()
                        .payload
                        .type_name()
                        .as_str()
                        .to_string(),
                );
                return CallbackProgression::Stop;
            }
        }
        CallbackProgression::Continue
    });
    found
}

#[allow(unused)]
fn _assert_traits() {
    let _ = core::marker::PhantomData::<_Mp>;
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

/// SIGINT/SIGTERM flag for loops that do not sleep in a WaitSet (the real-time plant, the
/// launcher).
pub mod signals {
    use std::sync::atomic::{AtomicBool, Ordering};
    static TERM: AtomicBool = AtomicBool::new(false);

    extern "C" fn on_signal(_: libc::c_int) {
        TERM.store(true, Ordering::SeqCst);
    }

    /// Installs handlers for SIGINT and SIGTERM that set the flag.
    pub fn install() {
        unsafe {
            libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
            libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
        }
    }

    pub fn terminated() -> bool {
        TERM.load(Ordering::SeqCst)
    }

    pub fn request() {
        TERM.store(true, Ordering::SeqCst);
    }
}

/// Absolute monotonic sleeps for pacing a clock master.
pub mod pacing {
    /// Monotonic now in ns.
    pub fn now_ns() -> u64 {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
        ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
    }

    /// Sleeps until the monotonic time `deadline_ns` (absolute, so it does not drift).
    pub fn sleep_until(deadline_ns: u64) {
        let ts = libc::timespec {
            tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
            tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
        };
        loop {
            let r = unsafe {
                libc::clock_nanosleep(
                    libc::CLOCK_MONOTONIC,
                    libc::TIMER_ABSTIME,
                    &ts,
                    std::ptr::null_mut(),
                )
            };
            if r != libc::EINTR || super::signals::terminated() {
                break;
            }
        }
    }
}

/// How long an observer waits after the plant's END for the last tick's stage outputs (it
/// stops as soon as the mixer's command of that tick is in; this bounds the wait when a stage
/// is down).
pub const END_GRACE: Duration = Duration::from_millis(20);

/// An observer after the plant's END: calls `drain` (which takes what came and says whether the
/// last tick is complete) every 200 µs until it returns true or [`END_GRACE`] has passed.
pub fn drain_until_complete(mut drain: impl FnMut() -> Result<bool>) -> Result<()> {
    let start = std::time::Instant::now();
    while !drain()? && start.elapsed() < END_GRACE {
        std::thread::sleep(Duration::from_micros(200));
    }
    Ok(())
}

/// How far the plant may run ahead of the slowest observer in lockstep, in ticks:
/// [`OBSERVER_WINDOW`], or `QUAD_OBSERVER_WINDOW` (8 to 252, so that an observer's buffer of
/// [`observer_buffer`] samples fits every topic's `max_buffer`; the bench's "before" rows). The
/// plant and the observers must agree: the launcher passes its environment to all of them.
pub fn observer_window() -> u64 {
    std::env::var("QUAD_OBSERVER_WINDOW")
        .ok()
        .and_then(|v| v.parse::<u64>().ok())
        .map_or(OBSERVER_WINDOW, |w| w.clamp(8, 252))
}

/// An observer's subscriber buffer: twice the window and a margin, so no sample is overwritten.
pub fn observer_buffer() -> usize {
    2 * observer_window() as usize + 8
}

/// Batching for observers (recorder, monitor) in lockstep: they wake on every truth sample, and
/// a wake-up, drain and acknowledgement per tick cost more than the recording itself (~26 µs
/// per tick in the recorder, mostly context switches). The plant may run
/// [`observer_window`] ticks ahead of an observer, so an observer can instead sleep after each
/// batch and take half the window at a time. The sleep adapts: it grows while a
/// batch holds fewer ticks than the target and shrinks when the plant came close to the window
/// (it may have waited for us). In real time the plant does not wait for observers: they sleep
/// a fixed [`ObserverBatch::REAL_TIME_SLEEP_NS`] after each batch (5 ticks), so that they wake
/// 100 times a second instead of 500 and leave the CPUs to the control chain; their subscriber
/// buffers hold more than 2 × [`observer_window`] samples. `QUAD_OBSERVER_BATCH=0`: no batching.
#[derive(Debug, Clone)]
pub struct ObserverBatch {
    enabled: bool,
    clock: Clock,
    window: u64,
    sleep_ns: u64,
    last_tick: Option<u64>,
}

impl ObserverBatch {
    const MIN_SLEEP_NS: u64 = 50_000;
    const MAX_SLEEP_NS: u64 = 2_000_000;
    /// Real time: the sleep after each batch.
    pub const REAL_TIME_SLEEP_NS: u64 = 10_000_000;

    /// Batching on, unless `QUAD_OBSERVER_BATCH=0`.
    pub fn new(clock: Clock) -> ObserverBatch {
        let off = std::env::var("QUAD_OBSERVER_BATCH").is_ok_and(|v| v == "0");
        ObserverBatch {
            enabled: !off,
            clock,
            window: observer_window(),
            sleep_ns: match clock {
                Clock::Lockstep => 200_000,
                _ => Self::REAL_TIME_SLEEP_NS,
            },
            last_tick: None,
        }
    }

    /// Call after a batch is drained and acknowledged up to `tick`: adapts the sleep to the
    /// ticks this batch held (lockstep), then sleeps.
    pub fn after(&mut self, tick: u64) {
        if !self.enabled {
            return;
        }
        if self.clock != Clock::Lockstep {
            pacing::sleep_until(pacing::now_ns() + self.sleep_ns);
            return;
        }
        // ticks per batch aimed at: half the window, so the plant is never held up
        let target = self.window / 2;
        let n = self
            .last_tick
            .map(|l| tick.saturating_sub(l))
            .unwrap_or(target);
        self.last_tick = Some(tick);
        self.sleep_ns = if n >= self.window * 3 / 4 {
            // the plant was at (or near) the end of its window: it may have waited for us
            self.sleep_ns / 2
        } else if n > 0 {
            // aim at the target, by at most a factor of 2 per batch
            let want = self.sleep_ns as f64 * target as f64 / n as f64;
            want.clamp(self.sleep_ns as f64 / 2.0, self.sleep_ns as f64 * 2.0) as u64
        } else {
            self.sleep_ns
        }
        .clamp(Self::MIN_SLEEP_NS, Self::MAX_SLEEP_NS);
        pacing::sleep_until(pacing::now_ns() + self.sleep_ns);
    }
}

/// Resume files: the last outputs of a stage, saved by the supervisor when the stage died, read
/// by the new instance so that it continues where the old one stopped (state lives in outputs).
pub mod resume {
    use super::*;
    use std::path::{Path, PathBuf};

    fn file(dir: &Path, stage: Stage, topic: &TopicSpec) -> PathBuf {
        dir.join(format!(
            "resume.{}.{}.bin",
            stage.name(),
            topic.name.replace('/', "_")
        ))
    }

    /// Saves `msg` for `stage`: the versioned type name, a newline, the message bytes.
    pub fn save<T: Message>(dir: &Path, stage: Stage, msg: &T) -> Result<()> {
        let mut bytes = T::versioned_name().as_bytes().to_vec();
        bytes.push(b'\n');
        bytes.extend_from_slice(ipc_types::as_bytes(msg));
        let path = file(dir, stage, T::TOPIC);
        std::fs::write(&path, bytes).with_context(|| format!("cannot write {}", path.display()))
    }

    /// Loads the saved message of `stage`, if there is one; a file of another layout version or
    /// size, or with invalid values, is an error naming the file.
    pub fn load<T: Message>(dir: &Path, stage: Stage) -> Result<Option<T>> {
        let path = file(dir, stage, T::TOPIC);
        let Ok(bytes) = std::fs::read(&path) else {
            return Ok(None);
        };
        let nl = bytes
            .iter()
            .position(|b| *b == b'\n')
            .ok_or_else(|| anyhow!("{}: not a resume file", path.display()))?;
        let name = String::from_utf8_lossy(&bytes[..nl]);
        if name != T::versioned_name() {
            anyhow::bail!(
                "{}: holds {name}, this binary needs {}",
                path.display(),
                T::versioned_name()
            );
        }
        let m: T = ipc_types::from_bytes(&bytes[nl + 1..]).ok_or_else(|| {
            anyhow!(
                "{}: {} bytes, expected {}",
                path.display(),
                bytes.len() - nl - 1,
                std::mem::size_of::<T>()
            )
        })?;
        m.validate()
            .map_err(|e| anyhow!("{}: {e}", path.display()))?;
        Ok(Some(m))
    }
}

/// The supervisor's control service (request-response) and its client.
pub mod control {
    use super::*;
    use iceoryx2::port::server::Server;

    type Factory = iceoryx2::service::port_factory::request_response::PortFactory<
        ipc::Service,
        ControlRequest,
        (),
        ControlResponse,
        (),
    >;

    fn open(node: &Node<ipc::Service>) -> Result<Factory> {
        let name: ServiceName = CONTROL_SERVICE.try_into().map_err(|e| anyhow!("{e:?}"))?;
        node.service_builder(&name)
            .request_response::<ControlRequest, ControlResponse>()
            .open_or_create()
            .map_err(|e| anyhow!("{CONTROL_SERVICE}: {e:?}"))
    }

    pub struct ControlServer {
        server: Server<ipc::Service, ControlRequest, (), ControlResponse, ()>,
    }

    impl ControlServer {
        pub fn new(rt: &Runtime) -> Result<ControlServer> {
            let server = open(&rt.node)?
                .server_builder()
                .create()
                .map_err(|e| anyhow!("control server: {e:?}"))?;
            Ok(ControlServer { server })
        }
        /// Answers every waiting request with `handle`.
        pub fn serve(
            &self,
            mut handle: impl FnMut(&ControlRequest) -> ControlResponse,
        ) -> Result<()> {
            while let Some(req) = self
                .server
                .receive()
                .map_err(|e| anyhow!("control receive: {e:?}"))?
            {
                let resp = handle(req.payload());
                req.send_copy(resp)
                    .map_err(|e| anyhow!("control respond: {e:?}"))?;
            }
            Ok(())
        }
    }

    /// Sends one request to the supervisor of `pipeline` and waits for its answer.
    pub fn request(
        pipeline: &str,
        req: ControlRequest,
        timeout: Duration,
    ) -> Result<ControlResponse> {
        let r = request_once(pipeline, req, timeout);
        if r.is_err() {
            // nothing answered: if the pipeline is not running, our node created its global
            // management segment, which iceoryx2 leaves behind
            super::sweep_if_only_global_mgmt(pipeline);
        }
        r
    }

    fn request_once(
        pipeline: &str,
        req: ControlRequest,
        timeout: Duration,
    ) -> Result<ControlResponse> {
        let config = domain_config(pipeline)?;
        let node = NodeBuilder::new()
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| anyhow!("{e:?}"))?;
        let svc = open(&node)?;
        let client = svc
            .client_builder()
            .create()
            .map_err(|e| anyhow!("control client: {e:?}"))?;
        let deadline = std::time::Instant::now() + timeout;
        let send = || {
            client
                .send_copy(req)
                .map_err(|e| anyhow!("control send: {e:?}"))
        };
        let mut pending = send()?;
        loop {
            if let Some(r) = pending
                .receive()
                .map_err(|e| anyhow!("control receive: {e:?}"))?
            {
                return Ok(*r.payload());
            }
            if std::time::Instant::now() > deadline {
                anyhow::bail!("no supervisor answered in pipeline `{pipeline}` (is it running?)");
            }
            std::thread::sleep(Duration::from_millis(2));
            if pending.number_of_server_connections() == 0 {
                // no server had the request (the supervisor is starting): send it again
                pending = send()?;
            }
        }
    }
}

/// Hot-swap: a new instance of a stage starts beside the old one as a **shadow**: it takes its
/// state from the old instance's last published output, steps on the same inputs with its
/// outputs held back, compares them with the old instance's, and once it has stepped
/// [`swap::IN_STEP_TICKS`] ticks in step and has no input waiting, announces
/// [`lifecycle::SWAP_READY`]. The old instance answers before its next step with
/// [`lifecycle::SWAP`] carrying the hand-over tick `H` (the first tick it did not step) and
/// exits; the new one sends its held outputs of ticks `>= H` and goes live. In lockstep no tick
/// is lost or stepped twice, and with the same binary and parameters the trajectory is
/// bit-identical to a run without the swap.
pub mod swap {
    use super::*;
    use std::cell::RefCell;

    /// Ticks the shadow must have stepped and compared before it may take over.
    pub const IN_STEP_TICKS: u64 = 50;

    /// The old instance's side: notices a shadow's SWAP_READY addressed to it.
    pub struct Retire {
        life: Input<StageStatus>,
    }

    impl Retire {
        pub fn new(rt: &Runtime) -> Result<Retire> {
            Ok(Retire {
                life: rt.subscriber::<StageStatus>(64, 0)?,
            })
        }
        pub fn waker(&self) -> &dyn Wake {
            &self.life
        }
        /// Call before stepping: when a shadow of this instance is ready, publishes the
        /// hand-over (the next tick) and returns true; the caller must then stop without
        /// stepping again.
        pub fn check(&self, rt: &mut Runtime) -> Result<bool> {
            while let Some(m) = self.life.take()? {
                if m.event == lifecycle::SWAP_READY
                    && m.stage == rt.stage as u64
                    && m.status as u64 == rt.instance
                    && rt.steps() > 0
                {
                    let h = rt.last_tick() + 1;
                    let text = format!("to {} at {h}", m.header.instance_id);
                    rt.lifecycle(lifecycle::SWAP, h as i64, &text);
                    tracing::info!(
                        "{}: handing over to instance {} at tick {h}",
                        rt.stage.name(),
                        m.header.instance_id
                    );
                    return Ok(true);
                }
            }
            Ok(false)
        }
    }

    struct State<S> {
        /// The old instance's outputs not yet compared.
        seen: VecDeque<S>,
        /// Ours, not yet compared.
        mine: VecDeque<S>,
        started_at: Option<u64>,
        compared: u64,
        identical: u64,
        max_diff: f64,
        ready: bool,
        lost: u64,
    }

    /// The new instance's side.
    pub struct Shadow<S: Message> {
        pub old: u64,
        watch: Input<S>,
        life: Input<StageStatus>,
        st: RefCell<State<S>>,
    }

    /// Bitwise equality of two messages, ignoring the transport fields (instance, sequence).
    pub fn same<S: Message>(a: &S, b: &S) -> bool {
        let (mut a, mut b) = (*a, *b);
        for m in [&mut a, &mut b] {
            let h = m.header_mut();
            h.instance_id = 0;
            h.seq = 0;
        }
        as_bytes(&a) == as_bytes(&b)
    }

    /// Largest absolute difference of the f64 fields (a crude distance for the report).
    fn diff<S: Message>(a: &S, b: &S) -> f64 {
        let (a, b) = (as_bytes(a), as_bytes(b));
        let words = a.len() / 8;
        (4..words) // skip the header (tick, sim time, instance, seq)
            .map(|i| {
                let x = f64::from_le_bytes(a[i * 8..i * 8 + 8].try_into().unwrap());
                let y = f64::from_le_bytes(b[i * 8..i * 8 + 8].try_into().unwrap());
                if x.is_finite() && y.is_finite() {
                    (x - y).abs()
                } else {
                    0.0
                }
            })
            .fold(0.0, f64::max)
    }

    impl<S: Message> Shadow<S> {
        /// Watches the old instance `old` (its state output `S` and the lifecycle topic).
        pub fn new(rt: &Runtime, old: u64) -> Result<Shadow<S>> {
            Ok(Shadow {
                old,
                watch: rt.subscriber::<S>(S::TOPIC.max_buffer, 1)?,
                life: rt.subscriber::<StageStatus>(64, 0)?,
                st: RefCell::new(State {
                    seen: VecDeque::new(),
                    mine: VecDeque::new(),
                    started_at: None,
                    compared: 0,
                    identical: 0,
                    max_diff: 0.0,
                    ready: false,
                    lost: 0,
                }),
            })
        }

        pub fn wakers(&self) -> [&dyn Wake; 2] {
            [&self.watch, &self.life]
        }

        fn drain(&self) -> Result<()> {
            let mut st = self.st.borrow_mut();
            while let Some(m) = self.watch.take()? {
                if m.header().instance_id == self.old {
                    st.seen.push_back(m);
                }
            }
            if !st.ready {
                // nothing on the lifecycle topic concerns us before SWAP_READY (the old
                // instance's answer comes after it): emptied, so that its heartbeats do not
                // keep the run loop finding an input it never takes (a busy loop, which under
                // SCHED_FIFO on a pinned CPU starved the old instance it waits for)
                while self.life.take()?.is_some() {}
            }
            while st.seen.len() > 4 * S::TOPIC.max_buffer {
                st.seen.pop_front();
            }
            Ok(())
        }

        /// Before the shadow has state: the newest output of the old instance, at tick `j`,
        /// for which `can_start(j)` says every input from `j + 1` on is at hand. The caller
        /// resumes from it and steps the inputs after `j`.
        pub fn start(&self, can_start: impl Fn(u64) -> bool) -> Result<Option<S>> {
            self.drain()?;
            let mut st = self.st.borrow_mut();
            let pick = st
                .seen
                .iter()
                .rev()
                .find(|m| can_start(m.header().tick))
                .copied();
            if let Some(m) = &pick {
                let j = m.header().tick;
                st.seen.retain(|x| x.header().tick > j);
                st.started_at = Some(j);
                tracing::info!("shadow: resumed from the old instance's output of tick {j}");
            }
            Ok(pick)
        }

        /// Whether the shadow has state.
        pub fn started(&self) -> bool {
            self.st.borrow().started_at.is_some()
        }

        /// Starts over (an input was lost while in shadow: the state is no longer exact).
        pub fn resync(&self) {
            let mut st = self.st.borrow_mut();
            tracing::warn!("shadow: input lost, resynchronising from the old instance");
            st.started_at = None;
            st.mine.clear();
            st.compared = 0;
            st.identical = 0;
        }

        /// Our state output of a tick (compared with the old instance's of the same tick).
        pub fn record(&self, mine: &S) {
            self.st.borrow_mut().mine.push_back(*mine);
        }

        fn compare(st: &mut State<S>) {
            loop {
                let (Some(a), Some(b)) = (st.mine.front(), st.seen.front()) else {
                    break;
                };
                let (ta, tb) = (a.header().tick, b.header().tick);
                if ta < tb {
                    st.mine.pop_front();
                } else if tb < ta {
                    st.seen.pop_front();
                } else {
                    st.compared += 1;
                    if same(a, b) {
                        st.identical += 1;
                    } else {
                        st.max_diff = st.max_diff.max(diff(a, b));
                    }
                    st.mine.pop_front();
                    st.seen.pop_front();
                }
            }
        }

        /// After stepping: compares, announces SWAP_READY once in step and `caught_up` (no
        /// input waiting), and returns the hand-over tick once the old instance answered.
        pub fn poll(&self, rt: &mut Runtime, caught_up: bool, lost: u64) -> Result<Option<u64>> {
            self.drain()?;
            let mut st = self.st.borrow_mut();
            if lost > st.lost {
                st.lost = lost;
                if !st.ready {
                    drop(st);
                    self.resync();
                    return Ok(None);
                }
                tracing::error!("shadow: input lost after SWAP_READY; taking over regardless");
            }
            Self::compare(&mut st);
            if !st.ready && st.started_at.is_some() && st.compared >= IN_STEP_TICKS && caught_up {
                st.ready = true;
                let text = format!(
                    "{}/{} same, max diff {:.3e}",
                    st.identical, st.compared, st.max_diff
                );
                tracing::info!(
                    "{}: in step with instance {} ({text}); ready",
                    rt.stage.name(),
                    self.old
                );
                rt.lifecycle(lifecycle::SWAP_READY, self.old as i64, &text);
            }
            if !st.ready {
                return Ok(None);
            }
            while let Some(m) = self.life.take()? {
                if m.event == lifecycle::SWAP
                    && m.stage == rt.stage as u64
                    && m.header.instance_id == self.old
                {
                    return Ok(Some(m.status as u64));
                }
                if m.event == lifecycle::EXIT
                    && m.stage == rt.stage as u64
                    && m.header.instance_id == self.old
                {
                    anyhow::bail!("the instance being replaced exited without handing over");
                }
            }
            Ok(None)
        }

        /// (compared, identical) so far.
        pub fn counts(&self) -> (u64, u64) {
            let st = self.st.borrow();
            (st.compared, st.identical)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_types::ImuCal;

    fn at(tick: u64) -> ImuCal {
        ImuCal {
            header: Header::at(tick),
            ..Default::default()
        }
    }

    /// A lockstep process's arguments in the test pipeline `pipeline`.
    fn lockstep_args(pipeline: &str, instance: u64) -> CommonArgs {
        CommonArgs {
            pipeline: pipeline.to_string(),
            clock: Clock::Lockstep,
            instance,
        }
    }

    /// With the expired-connection buffer cut from iceoryx2's 128 to [`expired_connection_buffer`],
    /// samples of publishers that went away before they were read are still delivered — here
    /// from more departed publishers than the topic has publisher slots (a stage restarted
    /// twice, or swapped, before its consumer woke up).
    #[test]
    fn samples_of_publishers_that_went_away_are_still_read() {
        let pipeline = format!("expired-{}", std::process::id());
        let args = |instance| lockstep_args(&pipeline, instance);
        let rx = Runtime::new(Stage::Attitude, &args(1)).unwrap();
        let input = rx.subscriber::<ImuCal>(16, 0).unwrap();
        let departed = ipc_types::IMU.max_publishers as u64 + 2;
        for p in 0..departed {
            let tx = Runtime::new(Stage::Sensors, &args(10 + p)).unwrap();
            let mut out = tx.publisher::<ImuCal>().unwrap();
            // the subscriber connects without reading (`has_samples` updates its connections),
            // then the samples are sent and the publisher goes away before any is read
            let _ = input.pending();
            for k in 0..2 {
                out.publish(at(2 * p + k)).unwrap();
            }
        }
        let mut ticks = Vec::new();
        while let Some(m) = input.take().unwrap() {
            ticks.push(m.header.tick);
        }
        drop((input, rx));
        sweep_shm(&pipeline);
        assert_eq!(ticks, (0..2 * departed).collect::<Vec<_>>());
        assert!(expired_connection_buffer() as u64 >= departed);
    }

    /// A stage built against other topic QoS than the running pipeline's (here a pipeline
    /// whose IMU topic was created with half the buffer) gets a clear error, not iceoryx2's
    /// variant name alone.
    #[test]
    fn a_topic_of_other_qos_fails_with_a_clear_error() {
        let pipeline = format!("qos-{}", std::process::id());
        let config = domain_config(&pipeline).unwrap();
        let node = NodeBuilder::new()
            .config(&config)
            .create::<ipc::Service>()
            .unwrap();
        let spec = &ipc_types::IMU;
        let name: ServiceName = spec.name.try_into().unwrap();
        let old = node
            .service_builder(&name)
            .publish_subscribe::<ImuCal>()
            .history_size(spec.history)
            .subscriber_max_buffer_size(spec.max_buffer / 2)
            .max_publishers(spec.max_publishers)
            .max_subscribers(spec.max_subscribers)
            .max_nodes(spec.max_nodes)
            .create()
            .unwrap();
        let args = CommonArgs {
            pipeline: pipeline.clone(),
            clock: Clock::Lockstep,
            instance: 1,
        };
        let rt = Runtime::new(Stage::Sensors, &args).unwrap();
        let err = match rt.publisher::<ImuCal>() {
            Ok(_) => None,
            Err(e) => Some(format!("{e:#}")),
        };
        drop((rt, old, node));
        sweep_shm(&pipeline);
        let err = err.expect("a publisher on a topic of other QoS must fail");
        assert!(err.contains("QoS mismatch"), "{err}");
        assert!(err.contains(spec.name) && err.contains("rebuild"), "{err}");
    }

    /// A sample loaned ahead is the one the next send uses: the subscriber gets every message
    /// once and in order, whether or not a loan was ready, and an output dropped with a loan
    /// outstanding leaves its runtime's list (and nothing behind in the pipeline).
    #[test]
    fn samples_loaned_ahead_carry_the_next_messages() {
        let pipeline = format!("ahead-{}", std::process::id());
        // (lockstep: no real-time placement or priority for the test's thread)
        let args = |instance| lockstep_args(&pipeline, instance);
        let rx = Runtime::new(Stage::Attitude, &args(1)).unwrap();
        let input = rx.subscriber::<ImuCal>(16, 0).unwrap();
        let mut tx = Runtime::new(Stage::Sensors, &args(2)).unwrap();
        // (whatever QUAD_LOAN_AHEAD says)
        tx.loan_ahead = true;
        let mut out = tx.publisher::<ImuCal>().unwrap();
        let _ = input.pending();
        // the lifecycle output and this one
        assert_eq!(tx.prepares.borrow().len(), 2);
        for k in 0..6 {
            if k % 2 == 0 {
                tx.prepare_outputs();
                assert!(out.ready.borrow().is_some(), "a sample loaned ahead at {k}");
            }
            out.publish(at(k)).unwrap();
            assert!(out.ready.borrow().is_none(), "the loan was used at {k}");
        }
        // twice in a row: still one loan, not two (of the publisher's two; a third fails)
        tx.prepare_outputs();
        tx.prepare_outputs();
        let extra = out.publisher.loan_uninit();
        assert!(extra.is_ok(), "one loan held ahead leaves one");
        assert!(
            out.publisher.loan_uninit().is_err(),
            "a second loan held ahead would have left none"
        );
        drop(extra);
        // held (a shadow) the messages wait with the loan; released, the loan carries the first
        out.hold();
        for k in 6..8 {
            out.publish(at(k)).unwrap();
        }
        assert!(out.ready.borrow().is_some());
        assert_eq!(out.release(6).unwrap(), 2);
        assert!(out.ready.borrow().is_none());
        let mut got = Vec::new();
        while let Some(m) = input.take().unwrap() {
            got.push((m.header.tick, m.header.seq));
        }
        drop(out);
        tx.prepare_outputs();
        let left = tx.prepares.borrow().len();
        drop((input, rx, tx));
        sweep_shm(&pipeline);
        assert_eq!(got, (0..8).map(|k| (k, k + 1)).collect::<Vec<_>>());
        assert_eq!(left, 1, "the dropped output leaves the list");
    }

    /// The due-tick doorbell (item 43): an attitude estimate rings heightflow's bell only on the
    /// ticks where a height is due, and in lockstep heightflow's attitude input sleeps on that
    /// bell (and does not spin); in real time it is the attitude input itself.
    #[test]
    fn attitude_rings_heightflows_due_tick_bell_only_on_height_ticks() {
        use ipc_types::{AttitudeEst, ATTITUDE, HEIGHT};
        let pipeline = format!("duebell-{}", std::process::id());
        let rx = Runtime::new(Stage::Heightflow, &lockstep_args(&pipeline, 1)).unwrap();
        let input = rx.subscriber::<AttitudeEst>(64, 0).unwrap();
        let tx = Runtime::new(Stage::Attitude, &lockstep_args(&pipeline, 2)).unwrap();
        let mut out = tx.publisher::<AttitudeEst>().unwrap();
        let Some(bells) = rx.bells() else {
            eprintln!("no doorbells on this kernel: nothing to test");
            drop((input, out, rx, tx));
            sweep_shm(&pipeline);
            return;
        };
        let wake = OnDueTicks::new(&input, &ATTITUDE, &HEIGHT, &rx);
        let slot = bell::due_bell(&ATTITUDE, &HEIGHT).unwrap();
        assert_eq!(wake.topic(), Some(slot));
        assert_eq!(wake.pending(), None, "the loop does not spin on it");
        let own = topic_index(&ATTITUDE);
        let mut rang = Vec::new();
        for k in 1..=11u64 {
            let before = (bells.snapshot(&[slot]), bells.snapshot(&[own]));
            out.publish(AttitudeEst {
                header: Header::at(k),
                ..Default::default()
            })
            .unwrap();
            let after = (bells.snapshot(&[slot]), bells.snapshot(&[own]));
            assert_ne!(before.1, after.1, "the topic's own bell rings at {k}");
            if before.0 != after.0 {
                rang.push(k);
            }
            wake.watch(&rx);
        }
        assert_eq!(rang, vec![5, 10]);
        assert!(
            !wake.warned.get(),
            "a publisher that rings both is not warned about"
        );
        // a publisher that rings only the topic's own bell (a binary from before): warned
        for _ in 0..25 {
            bells.ring(own);
            wake.watch(&rx);
        }
        assert!(wake.warned.get());
        // real time: the attitude input itself
        let rt_wake = OnDueTicks::with_clock(&input, &ATTITUDE, &HEIGHT, Clock::Realtime, true);
        assert_eq!(rt_wake.topic(), Some(own));
        assert_eq!(rt_wake.pending(), Some(true));
        drop((wake, rt_wake));
        drop((input, out, rx, tx));
        sweep_shm(&pipeline);
    }

    /// The real-time wait for a due secondary sample: none on a tick where nothing is due or
    /// the sample is already queued; a sample that comes during the wait ends it; a wait that
    /// runs out is not repeated until the producer sends something newer.
    #[test]
    fn a_due_sample_is_waited_for_a_while_and_a_silent_producer_only_once() {
        use ipc_types::HeightEst;
        let pipeline = format!("duewait-{}", std::process::id());
        let h = |tick: u64| HeightEst {
            header: Header::at(tick),
            ..Default::default()
        };
        let rx = Runtime::new(Stage::Controller, &lockstep_args(&pipeline, 1)).unwrap();
        let input = rx.subscriber::<HeightEst>(64, 0).unwrap();
        let tx = Runtime::new(Stage::Heightflow, &lockstep_args(&pipeline, 2)).unwrap();
        let mut out = tx.publisher::<HeightEst>().unwrap();
        let _ = input.pending(); // connected
        let mut q = Pending::default();
        // off in lockstep (its join waits by itself)
        assert_eq!(DueWait::new(Clock::Lockstep).budget_ns, 0);
        let mut w = DueWait::with_budget(20_000_000_000);
        assert!(HeightEst::TOPIC.due(10) && !HeightEst::TOPIC.due(11));
        // nothing due at 11, and the sample of 10 already queued: no wait
        w.wait(&rx, &input, &mut q, 11).unwrap();
        out.publish(h(10)).unwrap();
        input.drain_into(&mut q).unwrap();
        w.wait(&rx, &input, &mut q, 10).unwrap();
        assert_eq!(w.counts(), (0, 0));
        // the sample of 15 comes during the wait (from another thread, after 50 ms)
        let (go, ready) = std::sync::mpsc::channel::<()>();
        let p = pipeline.clone();
        let sender = std::thread::spawn(move || {
            let tx = Runtime::new(Stage::Heightflow, &lockstep_args(&p, 3)).unwrap();
            let mut out = tx.publisher::<HeightEst>().unwrap();
            go.send(()).unwrap();
            std::thread::sleep(Duration::from_millis(50));
            out.publish(h(15)).unwrap();
            std::thread::sleep(Duration::from_millis(200)); // (read before the port goes)
        });
        ready.recv().unwrap();
        w.wait(&rx, &input, &mut q, 15).unwrap();
        let came = q.back_tick();
        sender.join().unwrap();
        assert_eq!(came, Some(15), "the wait ended with the sample of its tick");
        assert_eq!(w.counts(), (1, 0));
        // a silent producer: one wait runs out, the next due tick does not wait (each tick
        // joined as the controller does, which empties the queue)
        q.join(15, Clock::Realtime);
        let mut w = DueWait::with_budget(1_000_000);
        w.wait(&rx, &input, &mut q, 20).unwrap();
        q.join(20, Clock::Realtime);
        assert_eq!(w.counts(), (1, 1));
        // it sends again, late: the sample is joined at 21, and the next due tick waits again
        out.publish(h(20)).unwrap();
        input.drain_into(&mut q).unwrap();
        assert!(matches!(q.join(21, Clock::Realtime), Join::Ready(Some(_))));
        w.wait(&rx, &input, &mut q, 25).unwrap();
        assert_eq!(w.counts(), (2, 2), "waiting again after a newer sample");
        w.wait(&rx, &input, &mut q, 30).unwrap();
        assert_eq!(
            w.counts(),
            (2, 2),
            "no second wait for a producer that ran out"
        );
        // on time again: no wait, and the next due tick waits
        out.publish(h(35)).unwrap();
        w.wait(&rx, &input, &mut q, 35).unwrap();
        assert_eq!(w.counts(), (2, 2));
        q.join(35, Clock::Realtime);
        w.wait(&rx, &input, &mut q, 40).unwrap();
        assert_eq!(w.counts(), (3, 3));
        drop((input, out, rx, tx));
        sweep_shm(&pipeline);
    }

    #[test]
    fn the_chain_is_dealt_over_the_cpus_in_turn() {
        // the control chain: plant, sensors, attitude, heightflow, controller, mixer
        let chain: [Stage; 6] = Stage::ALL[..6].try_into().unwrap();
        assert!(chain.iter().all(|s| !is_observer(*s)));
        let on = |cpus: &[usize]| chain.map(|s| chain_cpu(s, cpus));
        // 2 CPUs: every stage's consumer on the other CPU (attitude → controller excepted)
        assert_eq!(on(&[0, 1]), [0, 1, 0, 1, 0, 1].map(Some));
        // the CPUs the process may use, not 0..n
        assert_eq!(on(&[2, 5]), [2, 5, 2, 5, 2, 5].map(Some));
        assert_eq!(on(&[0, 1, 2, 3]), [0, 1, 2, 3, 0, 1].map(Some));
        // one CPU: nothing to deal; observers are never pinned so
        assert_eq!(on(&[3]), [None; 6]);
        for s in [Stage::Recorder, Stage::Monitor, Stage::Supervisor] {
            assert_eq!(chain_cpu(s, &[0, 1]), None);
        }
    }

    #[test]
    fn cpu_latency_values_are_whole_microseconds_not_below_zero() {
        assert_eq!(CpuLatencyRequest::parse("0"), Some(0));
        assert_eq!(CpuLatencyRequest::parse(" 20 "), Some(20));
        assert_eq!(CpuLatencyRequest::parse("-1"), None);
        assert_eq!(CpuLatencyRequest::parse("1.5"), None);
        assert_eq!(CpuLatencyRequest::parse("fast"), None);
        // outside real time nothing is requested, whatever the environment says
        assert!(CpuLatencyRequest::from_env(Clock::Lockstep).is_none());
    }

    #[test]
    fn pending_sorts_in_and_drops_repeats() {
        let mut q = Pending::<ImuCal>::default();
        assert!(q.push(at(10)));
        assert!(q.push(at(12)));
        // the new instance of a hand-over sending tick 12 again; the old one's 11 arriving late
        assert!(!q.push(at(12)));
        assert!(q.push(at(11)));
        assert!(!q.push(at(10)));
        assert_eq!(q.repeats(), 2);
        assert_eq!(q.pop().unwrap().header.tick, 10);
        // a tick older than one taken out is a repeat, even if never queued
        assert!(!q.push(at(9)));
        assert!(q.push(at(13)));
        let ticks: Vec<u64> = std::iter::from_fn(|| q.pop().map(|m| m.header.tick)).collect();
        assert_eq!(ticks, [11, 12, 13]);
        // history re-delivered later: repeats
        assert!(!q.push(at(12)));
        assert!(!q.push(at(13)));
        assert!(q.push(at(14)));
        assert_eq!(q.repeats(), 5);
    }

    #[test]
    fn lockstep_join_waits_only_for_a_due_sample() {
        let mut q = Pending::<ImuCal>::default();
        q.push(at(5));
        q.push(at(7));
        assert!(matches!(q.join(5, Clock::Lockstep), Join::Ready(Some(m)) if m.header.tick == 5));
        assert!(matches!(q.join(6, Clock::Lockstep), Join::Wait));
        assert!(matches!(q.join(7, Clock::Lockstep), Join::Ready(Some(_))));
    }

    #[test]
    fn a_late_sample_does_not_move_the_schedule() {
        let t0 = 1_000_000_000u64;
        let on_time = |k: u64| t0 + k * TICK_NS + 30_000;
        let mut s = Schedule::default();
        assert_eq!(s.due(1), None);
        for k in 0..10 {
            s.observe(on_time(k), k);
        }
        assert_eq!(s.due(10), Some(on_time(10)));
        // a stall: tick 10 found 8 ms late, 11–13 in the burst after it
        for k in 10..14 {
            s.observe(t0 + 14 * TICK_NS + 50_000, k);
        }
        assert_eq!(s.due(14), Some(on_time(14)), "still the plant's schedule");
        // a faster chain is followed at once
        s.observe(on_time(14) - 10_000, 14);
        assert_eq!(s.due(15), Some(on_time(15) - 10_000));
    }

    #[test]
    fn a_schedule_that_moved_later_is_followed_within_two_epochs() {
        let mut s = Schedule::default();
        let n = Schedule::EPOCH as u64;
        for k in 0..n {
            s.observe(k * TICK_NS, k);
        }
        // the plant restarted 0.5 ms later in its tick
        for k in n..3 * n {
            s.observe(k * TICK_NS + 500_000, k);
        }
        assert_eq!(s.due(3 * n), Some(3 * n * TICK_NS + 500_000));
    }
}
