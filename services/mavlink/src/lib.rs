//! The MAVLink bridge: a process of the pipeline (`quad-mavlink`; `flightctl run --mavlink
//! udpout:HOST:PORT` starts it, the supervisor restarts and stops it) that shows the vehicle to
//! a ground station and takes its commands, over UDP in MAVLink 2 (common dialect).
//!
//! | file | what |
//! |---|---|
//! | `ned.rs` | the one conversion between the stack's frames and north-east-down |
//! | `link.rs` | the UDP socket, framing, signing and who may talk to the vehicle |
//! | `telemetry.rs` | the messages built from the stack's outputs |
//! | `commands.rs` | COMMAND_LONG, COMMAND_INT and position targets as the commander's commands |
//! | `modes.rs` | flight modes in PX4's custom-mode layout, read from the commander and set |
//! | `mission.rs` | the mission protocol and missions as the commander's waypoints |
//! | `params.rs` | gains.toml as MAVLink parameters |
//! | `plan_file.rs` | a QGroundControl `.plan` as the commander's waypoints (`flightctl cmd mission`) |
//! | `requests.rs` | the thread that carries out commands, parameter sets and the setpoint stream |
//! | `topics.rs` | the stack's topics it reports from |
//!
//! It reads the stack's topics like `flightctl topic` does (no writer waits for it), sends
//! commands through the supervisor like `flightctl cmd` (the one writer of `quad/command`), and
//! sets a parameter by hot-swapping the stages that read it (`flightctl swap --set`).

pub mod commands;
pub mod link;
pub mod mission;
pub mod modes;
pub mod ned;
pub mod params;
pub mod plan_file;
pub mod requests;
pub mod telemetry;
mod topics;

use ::mavlink::dialects::common::*;
use anyhow::{Context, Result};
use ipc_types::*;
use link::{Incoming, Link, Peer};
use params::Params;
use quad_config::StackConfig;
use requests::{After, Answer, Request, Worker};
use std::collections::BTreeMap;
use std::net::IpAddr;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use telemetry::Latest;
use topics::Topics;

/// `quad-mavlink`: the bridge process (the supervisor starts it for `run --mavlink`).
#[derive(Debug, Clone, clap::Parser)]
#[command(
    name = "quad-mavlink",
    about = "The MAVLink bridge of a pipeline (started by `flightctl run --mavlink`)"
)]
pub struct BridgeArgs {
    /// The ground station: `udpout:HOST:PORT` (QGroundControl listens on 14550).
    #[arg(long)]
    pub url: String,
    /// The address to bind (default: the loopback address; a ground station on another
    /// machine needs e.g. `--bind 0.0.0.0`).
    #[arg(long)]
    pub bind: Option<IpAddr>,
    /// Take commands from any sender, not only the ground station's address and port.
    #[arg(long)]
    pub accept_any_sender: bool,
    /// MAVLink 2 signing key file (64 hex digits): every frame is signed, and frames in
    /// without a valid signature are refused and counted.
    #[arg(long)]
    pub signing_key: Option<PathBuf>,
    /// Folder with the run's vehicle.toml and gains.toml (the values in effect).
    #[arg(long)]
    pub config: PathBuf,
    /// Where the bridge's counts go (mavlink.json; the run folder).
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[command(flatten)]
    pub common: runtime::CommonArgs,
}

/// How long the bridge goes on reporting once the run ends after a landing (the supervisor
/// waits 3 s for a stage to stop): a ground station sees the vehicle down and disarmed.
pub const LANDED_GRACE: Duration = Duration::from_secs(2);

/// Runs the bridge until SIGTERM (and [`LANDED_GRACE`] more after a landing).
pub fn run(args: &BridgeArgs) -> Result<()> {
    let config = StackConfig::load_dir(&args.config)?;
    let link_cfg = config.gains.mavlink.clone();
    let key = args
        .signing_key
        .as_deref()
        .map(link::load_key)
        .transpose()?;
    let gcs = link::parse_url(&args.url)?;
    let link = Link::open(
        gcs,
        args.bind,
        args.accept_any_sender,
        key,
        link_cfg.system_id as u8,
    )?;
    let mut rt = runtime::Runtime::new(Stage::Mavlink, &args.common)?;
    runtime::signals::install();
    let mut bridge = Bridge::new(args, config, link)?;
    rt.announce();
    tracing::info!(
        "mavlink: {} -> {gcs}{}{}",
        bridge.link.local_addr()?,
        if args.accept_any_sender {
            ", commands from any sender"
        } else {
            ""
        },
        if bridge.link.signing() {
            ", signed"
        } else {
            ""
        }
    );
    let mut last_tick = 0;
    while !runtime::signals::terminated() {
        if let Err(e) = bridge.step() {
            if bridge.landed() {
                break; // the run ended after the landing: its topics go
            }
            return Err(e);
        }
        if let Some(s) = bridge.latest.setpoint {
            if s.header.tick > last_tick {
                last_tick = s.header.tick;
                rt.stepped(last_tick);
            }
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    bridge.grace();
    bridge.write_counts();
    tracing::info!("mavlink: {}", serde_json::to_string(&bridge.counts())?);
    rt.finish(0)
}

/// A message the bridge sends by itself, at its rate (SET_MESSAGE_INTERVAL changes it).
struct Streamed {
    id: u32,
    default: Duration,
    /// `None`: not sent.
    period: Option<Duration>,
    next: Instant,
}

/// The messages streamed: the slow ones every second, the rest at `mavlink.telemetry_hz`.
const SLOW: &[u32] = &[0, 1, 24, 42, 245];
const FAST: &[u32] = &[30, 32, 33, 106, 132];

struct Bridge {
    link: Link,
    config: StackConfig,
    params: Params,
    /// Parameter sets under way: (index, value).
    pending: Vec<(usize, f64)>,
    worker: Worker,
    topics: Topics,
    latest: Latest,
    geo: ned::Geodetic,
    out: Option<PathBuf>,
    started: Instant,
    next_counts: Instant,
    streams: Vec<Streamed>,
    missions: mission::Missions,
    /// The mission the commander flies for the ground station, if any.
    flying: Option<mission::Flying>,
    /// Whether the ground station's setpoint stream is followed as OFFBOARD.
    offboard: bool,
    setpoint_timeout: Duration,
    /// Commands answered, by result.
    answered: BTreeMap<String, u64>,
    /// Messages taken no action on, by name (or id, for the dialect's unknown ones: `link`).
    dropped: BTreeMap<String, u64>,
    /// Modes asked for, by name.
    modes: BTreeMap<String, u64>,
    targets: u64,
    targets_refused: u64,
    gcs_heartbeats: u64,
    pings: u64,
    /// The id of the last STATUSTEXT sent in chunks.
    notes: u16,
}

impl Bridge {
    fn new(args: &BridgeArgs, config: StackConfig, link: Link) -> Result<Bridge> {
        let m = &config.gains.mavlink;
        let now = Instant::now();
        let fast = Duration::from_secs_f64(1.0 / m.telemetry_hz);
        let streams = SLOW
            .iter()
            .map(|id| (*id, Duration::from_secs(1)))
            .chain(FAST.iter().map(|id| (*id, fast)))
            .map(|(id, d)| Streamed {
                id,
                default: d,
                period: Some(d),
                next: now,
            })
            .collect();
        Ok(Bridge {
            params: Params::of(&config.gains).context("gains.toml as parameters")?,
            pending: Vec::new(),
            worker: Worker::start(
                &args.common.pipeline,
                Duration::from_secs_f64(m.setpoint_timeout_s),
            ),
            setpoint_timeout: Duration::from_secs_f64(m.setpoint_timeout_s),
            topics: Topics::new(&args.common.pipeline),
            latest: Latest::default(),
            geo: ned::Geodetic { origin: m.origin },
            out: args.out.clone(),
            started: now,
            next_counts: now,
            streams,
            missions: Default::default(),
            flying: None,
            offboard: false,
            answered: Default::default(),
            dropped: Default::default(),
            modes: Default::default(),
            targets: 0,
            targets_refused: 0,
            gcs_heartbeats: 0,
            pings: 0,
            notes: 0,
            link,
            config,
        })
    }

    fn step(&mut self) -> Result<()> {
        self.topics.read(&mut self.latest)?;
        for m in self.link.receive()? {
            self.handle(m);
        }
        let answers: Vec<Answer> = self.worker.answers.try_iter().collect();
        for a in answers {
            self.answer(a);
        }
        let now = Instant::now();
        let (out, note) = self.missions.tick(now);
        self.send_mission(out, note);
        self.follow_mission();
        if self.offboard
            && (!self.airborne()
                || self
                    .worker
                    .stream_age()
                    .is_none_or(|a| a > self.setpoint_timeout))
        {
            // the stream stopped (the worker holds) or the vehicle came down
            self.offboard = false;
        }
        let due: Vec<u32> = self
            .streams
            .iter_mut()
            .filter_map(|s| {
                let p = s.period?;
                (now >= s.next).then(|| {
                    s.next = if now - s.next > p {
                        now + p
                    } else {
                        s.next + p
                    };
                    s.id
                })
            })
            .collect();
        for id in due {
            if let Some(m) = self.message(id) {
                self.link.send(&m);
            }
        }
        if now >= self.next_counts {
            self.next_counts = now + Duration::from_secs(1);
            self.write_counts();
        }
        Ok(())
    }

    /// Whether the commander's newest setpoint is down after the landing.
    fn landed(&self) -> bool {
        self.latest
            .setpoint
            .is_some_and(|s| s.phase == phase::LANDED)
    }

    /// After the run ended with a landing: the vehicle's last state (down, disarmed), a few
    /// times a second for [`LANDED_GRACE`] (and PINGs answered).
    #[allow(deprecated)]
    fn grace(&mut self) {
        let _ = self.topics.read(&mut self.latest);
        if !self.landed() {
            return;
        }
        self.follow_mission();
        let gcs = self.link.gcs;
        self.note_to(gcs, MavSeverity::MAV_SEVERITY_INFO, "landed: the run ends");
        let end = Instant::now() + LANDED_GRACE;
        while Instant::now() < end {
            for id in [0, 1, 245, 42] {
                if let Some(m) = self.message(id) {
                    self.link.send(&m);
                }
            }
            if let Ok(ms) = self.link.receive() {
                for m in ms {
                    if let link::Payload::Message(MavMessage::PING(p)) = &m.message {
                        self.ping(p, m.peer());
                    }
                }
            }
            std::thread::sleep(Duration::from_millis(250));
        }
    }

    fn airborne(&self) -> bool {
        self.latest
            .setpoint
            .is_some_and(|s| matches!(s.phase, phase::TAKE_OFF | phase::HOVER))
    }

    /// The mode a ground station sees.
    fn mode(&self) -> modes::Mode {
        modes::reported(self.latest.setpoint.as_ref(), self.offboard)
    }

    /// A message by its id (streamed, or asked for with MAV_CMD_REQUEST_MESSAGE).
    fn message(&self, id: u32) -> Option<MavMessage> {
        let l = &self.latest;
        Some(match id {
            0 => telemetry::heartbeat(l, self.mode()),
            1 => telemetry::sys_status(l),
            24 => telemetry::gps_raw_int(l),
            30 => telemetry::attitude(l.attitude.as_ref()?),
            32 => telemetry::local_position(l.height.as_ref()?, l.attitude.as_ref()),
            33 => telemetry::global_position(l.height.as_ref()?, l.attitude.as_ref(), &self.geo),
            42 => telemetry::mission_current(
                self.missions.current,
                self.missions.items.len() as u16,
                self.flying.as_ref().map(|f| f.finished),
            ),
            106 => telemetry::optical_flow(l.flow.as_ref()?, l.height.map(|h| h.height)),
            132 => {
                let hf = &self.config.gains.height_flow;
                telemetry::distance_sensor(l.range.as_ref()?, [hf.range_min, hf.range_max])
            }
            148 => telemetry::autopilot_version(self.config.gains.mavlink.system_id as u64),
            242 => telemetry::home_position(&self.geo),
            245 => telemetry::extended_sys_state(l),
            300 => telemetry::protocol_version(),
            _ => return None,
        })
    }

    fn for_us(&self, system: u8, component: u8) -> bool {
        let me = self.config.gains.mavlink.system_id as u8;
        (system == 0 || system == me) && (component == 0 || component == link::COMPONENT_ID)
    }

    fn drop_message(&mut self, name: &str) {
        *self.dropped.entry(name.to_string()).or_default() += 1;
    }

    fn handle(&mut self, m: Incoming) {
        let to = m.peer();
        let message = match m.message {
            link::Payload::Message(message) => message,
            link::Payload::UnknownCommand {
                command,
                target_system,
                target_component,
            } => {
                if self.for_us(target_system, target_component) {
                    *self
                        .answered
                        .entry("MAV_RESULT_UNSUPPORTED".into())
                        .or_default() += 1;
                    self.link.send_ack_of_number(
                        to.addr,
                        command,
                        MavResult::MAV_RESULT_UNSUPPORTED,
                        (to.system, to.component),
                    );
                } else {
                    self.drop_message("COMMAND (for another system)");
                }
                return;
            }
        };
        let name = ::mavlink::Message::message_name(&message);
        let us = |s: &Self, system: u8, component: u8| s.for_us(system, component);
        match message {
            MavMessage::HEARTBEAT(_) => self.gcs_heartbeats += 1,
            #[allow(deprecated)]
            MavMessage::PING(p) if p.target_system == 0 => self.ping(&p, to),
            MavMessage::PARAM_REQUEST_LIST(r) if us(self, r.target_system, r.target_component) => {
                for i in 0..self.params.list.len() {
                    self.param_value(i, to);
                }
            }
            MavMessage::PARAM_REQUEST_READ(r) if us(self, r.target_system, r.target_component) => {
                let i = if r.param_index >= 0 {
                    Some(r.param_index as usize).filter(|i| *i < self.params.list.len())
                } else {
                    r.param_id.to_str().ok().and_then(|id| self.params.find(id))
                };
                match i {
                    Some(i) => self.param_value(i, to),
                    None => self.drop_message("PARAM_REQUEST_READ (no such parameter)"),
                }
            }
            MavMessage::PARAM_SET(r) if us(self, r.target_system, r.target_component) => {
                self.param_set(&r, to)
            }
            MavMessage::COMMAND_LONG(c) if us(self, c.target_system, c.target_component) => {
                let action = commands::of_command_long(&c, &self.context());
                self.command(c.command, action, to)
            }
            MavMessage::COMMAND_INT(c) if us(self, c.target_system, c.target_component) => {
                let action = commands::of_command_int(&c, &self.context());
                self.command(c.command, action, to)
            }
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(t)
                if us(self, t.target_system, t.target_component) =>
            {
                self.targets += 1;
                match commands::of_position_target(&t) {
                    Ok(target) => self.worker.target(target),
                    Err(why) => {
                        self.targets_refused += 1;
                        self.note_to(
                            to.addr,
                            MavSeverity::MAV_SEVERITY_WARNING,
                            &format!("target refused: {why}"),
                        );
                    }
                }
            }
            MavMessage::MISSION_COUNT(c) if us(self, c.target_system, c.target_component) => {
                let out = self.missions.count(&c, to, Instant::now());
                self.send_mission(out, None);
            }
            MavMessage::MISSION_ITEM_INT(i) if us(self, i.target_system, i.target_component) => {
                let check = self.mission_check();
                let (out, note) = self.missions.item(&i, to, Instant::now(), check);
                self.send_mission(out, note);
            }
            MavMessage::MISSION_REQUEST_LIST(r)
                if us(self, r.target_system, r.target_component) =>
            {
                let out = self.missions.list(&r, to);
                self.send_mission(out, None);
            }
            MavMessage::MISSION_REQUEST_INT(r) if us(self, r.target_system, r.target_component) => {
                let out = self.missions.send_item(r.seq, r.mission_type, to);
                self.send_mission(out, None);
            }
            #[allow(deprecated)]
            MavMessage::MISSION_REQUEST(r) if us(self, r.target_system, r.target_component) => {
                // (the older request: answered with the INT item all the same)
                let out = self.missions.send_item(r.seq, r.mission_type, to);
                self.send_mission(out, None);
            }
            MavMessage::MISSION_CLEAR_ALL(c) if us(self, c.target_system, c.target_component) => {
                let out = self.missions.clear(&c, to);
                self.send_mission(out, None);
            }
            #[allow(deprecated)]
            MavMessage::MISSION_SET_CURRENT(c) if us(self, c.target_system, c.target_component) => {
                if let Err(why) = self.set_current(c.seq) {
                    self.note_to(to.addr, MavSeverity::MAV_SEVERITY_WARNING, &why);
                }
                if let Some(m) = self.message(42) {
                    self.link.send_to(to.addr, &m);
                }
            }
            // the ground station's answer to the end of a download
            MavMessage::MISSION_ACK(a) if us(self, a.target_system, a.target_component) => {}
            _ => self.drop_message(name),
        }
    }

    /// PING (deprecated in the common dialect, still sent by MAVSDK): answered to its sender.
    #[allow(deprecated)]
    fn ping(&mut self, p: &PING_DATA, to: Peer) {
        self.pings += 1;
        self.link.send_to(
            to.addr,
            &MavMessage::PING(PING_DATA {
                time_usec: p.time_usec,
                seq: p.seq,
                target_system: to.system,
                target_component: to.component,
            }),
        );
    }

    /// What a command's meaning depends on: the globe, the take-off height, the setpoint.
    fn context(&self) -> commands::Context {
        let i = self
            .params
            .find(params::TAKEOFF_ALT)
            .expect("the bridge's own");
        commands::Context {
            geo: self.geo,
            takeoff_alt: self.params.list[i].value,
            here: self.here(),
        }
    }

    /// Where the setpoint is: x, y, height (the start point before the first).
    fn here(&self) -> [f64; 3] {
        self.latest
            .setpoint
            .map_or([0.0; 3], |s| [s.position[0], s.position[1], s.height])
    }

    /// The check of an uploaded mission: its waypoints flyable from here.
    fn mission_check(
        &self,
    ) -> impl Fn(&[MISSION_ITEM_INT_DATA]) -> Result<(), (MavMissionResult, String)> {
        let (geo, here) = (self.geo, self.here());
        let yaw = self.latest.setpoint.map_or(0.0, |s| s.yaw.to_degrees());
        let fence = self.config.gains.commander.clone();
        move |items| {
            mission::plan(items, 0, &geo, here, yaw, MAX_WAYPOINTS, |w| {
                fence.inside(w)
            })
            .map(|_| ())
        }
    }

    fn send_mission(&mut self, out: Vec<mission::Out>, note: Option<String>) {
        for (p, m) in out {
            self.link.send_to(p.addr, &m);
        }
        if let Some(n) = note {
            tracing::info!("mavlink: {n}");
            let gcs = self.link.gcs;
            self.note_to(gcs, MavSeverity::MAV_SEVERITY_WARNING, &n);
        }
    }

    /// The commander's progress through the ground station's mission: items reached, the
    /// current one, the landing that ends it.
    fn follow_mission(&mut self) {
        let Some(s) = self.latest.setpoint else {
            return;
        };
        let Some(f) = self.flying.as_mut() else {
            return;
        };
        if s.header.tick < f.from_tick {
            return; // a setpoint from before the commander took it
        }
        if !f.is_flown_by(
            s.mission_len,
            matches!(s.phase, phase::LAND | phase::LANDED),
        ) {
            self.flying = None;
            return;
        }
        let p = f.follow(s.mission_index, s.phase == phase::LANDED);
        if p.land {
            f.landing_sent = true;
        }
        let changed = p.current != self.missions.current;
        self.missions.current = p.current;
        for seq in p.reached {
            self.link.send(&MavMessage::MISSION_ITEM_REACHED(
                MISSION_ITEM_REACHED_DATA { seq },
            ));
        }
        if changed {
            if let Some(m) = self.message(42) {
                self.link.send(&m);
            }
        }
        if p.land {
            let gcs = Peer {
                addr: self.link.gcs,
                system: 0,
                component: 0,
            };
            let r = Request::Command {
                cmd: MavCmd::MAV_CMD_NAV_LAND,
                text: quad_client::command::CommandText::of("land"),
                after: After::Keep,
                to: gcs,
            };
            if self.worker.submit(r).is_err() {
                // busy: tried again on the next step
                if let Some(f) = self.flying.as_mut() {
                    f.landing_sent = false;
                }
            }
        }
    }

    fn param_value(&mut self, i: usize, to: Peer) {
        let p = &self.params.list[i];
        let m = MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
            param_value: params::wire(p.value),
            param_count: self.params.list.len() as u16,
            param_index: i as u16,
            param_id: p.id.as_str().into(),
            param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
        });
        self.link.send_to(to.addr, &m);
    }

    fn param_set(&mut self, r: &PARAM_SET_DATA, to: Peer) {
        let Some(i) = r.param_id.to_str().ok().and_then(|id| self.params.find(id)) else {
            self.note_to(
                to.addr,
                MavSeverity::MAV_SEVERITY_WARNING,
                "no such parameter",
            );
            return;
        };
        let value = params::from_wire(r.param_value);
        if params::wire(value) == params::wire(self.params.list[i].value) {
            return self.param_value(i, to);
        }
        if self.params.list[i].id == params::TAKEOFF_ALT {
            // the bridge's own: a height inside the flight area
            let top = self.config.gains.commander.fence_max[2];
            if !(value > 0.0 && value <= top) {
                return self.refuse_param(i, to, &format!("{value} m: not in (0, {top}] m"));
            }
            self.params.list[i].value = value;
            tracing::info!("mavlink: {} = {value}", params::TAKEOFF_ALT);
            return self.param_value(i, to);
        }
        if self.pending.iter().any(|(j, v)| *j == i && *v == value) {
            return; // a ground station's repeat while the swap is under way
        }
        let set = match self.params.override_for(i, value) {
            Ok(set) => set,
            Err(e) => return self.refuse_param(i, to, &format!("{e:#}")),
        };
        if let Err(e) = self
            .config
            .clone()
            .with_overrides(std::slice::from_ref(&set))
        {
            return self.refuse_param(i, to, &format!("{e:#}"));
        }
        let owners = self.params.list[i].owners;
        match self.worker.submit(Request::Param {
            index: i,
            value,
            set,
            owners,
            to,
        }) {
            Ok(()) => self.pending.push((i, value)),
            Err(_) => self.refuse_param(i, to, "busy: try again"),
        }
    }

    /// Answers a parameter set that was not taken with the old value, and says why.
    fn refuse_param(&mut self, i: usize, to: Peer, why: &str) {
        tracing::info!("mavlink: {} not set: {why}", self.params.list[i].id);
        let text = format!("{}: {why}", self.params.list[i].id);
        self.note_to(to.addr, MavSeverity::MAV_SEVERITY_WARNING, &text);
        self.param_value(i, to);
    }

    /// A COMMAND_LONG's or COMMAND_INT's action carried out, or answered.
    fn command(&mut self, command: MavCmd, action: commands::Action, to: Peer) {
        use commands::Action;
        match action {
            Action::Command(text) => self.submit(command, text, After::Replace, to),
            Action::Send(id) => match self.message(id) {
                Some(m) => {
                    self.command_ack(command, MavResult::MAV_RESULT_ACCEPTED, to);
                    self.link.send_to(to.addr, &m);
                }
                None => self.command_ack(command, MavResult::MAV_RESULT_TEMPORARILY_REJECTED, to),
            },
            Action::Refuse(result, _why) => self.command_ack(command, result, to),
            Action::Mode(m) => {
                *self.modes.entry(m.name().into()).or_default() += 1;
                self.set_mode(command, m, to)
            }
            Action::MissionStart(first) => self.start_mission(command, first, to),
            Action::SetCurrent(seq) => match self.set_current(seq) {
                Ok(()) => self.command_ack(command, MavResult::MAV_RESULT_ACCEPTED, to),
                Err(why) => self.deny(command, to, &why),
            },
            Action::Interval { id, interval_us } => {
                let Some(s) = self.streams.iter_mut().find(|s| s.id == id && id != 0) else {
                    return self.deny(command, to, &format!("message {id} is not streamed"));
                };
                s.period = if interval_us < 0.0 {
                    None
                } else if interval_us == 0.0 {
                    Some(s.default)
                } else {
                    // at most 100 per second
                    Some(Duration::from_secs_f64((interval_us * 1e-6).max(0.01)))
                };
                s.next = Instant::now();
                self.command_ack(command, MavResult::MAV_RESULT_ACCEPTED, to)
            }
        }
    }

    fn deny(&mut self, command: MavCmd, to: Peer, why: &str) {
        self.note_to(to.addr, MavSeverity::MAV_SEVERITY_WARNING, why);
        self.command_ack(command, MavResult::MAV_RESULT_DENIED, to);
    }

    fn submit(
        &mut self,
        cmd: MavCmd,
        text: quad_client::command::CommandText,
        after: After,
        to: Peer,
    ) {
        let r = Request::Command {
            cmd,
            text,
            after,
            to,
        };
        if self.worker.submit(r).is_err() {
            self.command_ack(cmd, MavResult::MAV_RESULT_TEMPORARILY_REJECTED, to);
        }
    }

    /// MAV_CMD_DO_SET_MODE: a mode as the commander's command (offboard: the bridge's own,
    /// taken while a setpoint stream flows in the air, as PX4 does).
    fn set_mode(&mut self, command: MavCmd, m: modes::Mode, to: Peer) {
        use modes::Mode;
        use quad_client::command::CommandText;
        let ground = !self.airborne();
        match m {
            Mode::Offboard => {
                if ground {
                    return self.deny(command, to, "offboard: take off first");
                }
                if self
                    .worker
                    .stream_age()
                    .is_none_or(|a| a > self.setpoint_timeout)
                {
                    return self.deny(command, to, "offboard: no setpoint stream flowing");
                }
                self.offboard = true;
                self.flying = None;
                self.command_ack(command, MavResult::MAV_RESULT_ACCEPTED, to);
            }
            // on the ground the vehicle holds already
            Mode::Hold | Mode::Ready if ground => {
                self.command_ack(command, MavResult::MAV_RESULT_ACCEPTED, to)
            }
            Mode::Ready => self.deny(command, to, "ready: in the air (land first)"),
            Mode::Hold => {
                self.offboard = false;
                self.submit(command, CommandText::of("hold"), After::Replace, to)
            }
            Mode::Land => self.submit(command, CommandText::of("land"), After::Replace, to),
            Mode::Takeoff => {
                let h = self.context().takeoff_alt;
                let text = CommandText {
                    target: Some([0.0, 0.0, h]),
                    ..CommandText::of("takeoff")
                };
                self.submit(command, text, After::Replace, to)
            }
            Mode::Mission => {
                let first = self.missions.current;
                self.start_mission(command, first, to)
            }
        }
    }

    /// The uploaded mission from item `first`, as the commander's mission.
    fn start_mission(&mut self, command: MavCmd, first: u16, to: Peer) {
        if self.missions.items.is_empty() {
            return self.deny(command, to, "mission: none uploaded");
        }
        if !self.airborne() {
            return self.deny(command, to, "mission: take off first");
        }
        let yaw = self.latest.setpoint.map_or(0.0, |s| s.yaw.to_degrees());
        let fence = self.config.gains.commander.clone();
        let plan = match mission::plan(
            &self.missions.items,
            first,
            &self.geo,
            self.here(),
            yaw,
            MAX_WAYPOINTS,
            |w| fence.inside(w),
        ) {
            Ok(p) => p,
            Err((_, why)) => return self.deny(command, to, &format!("mission: {why}")),
        };
        let text = quad_client::command::CommandText {
            waypoints: plan.waypoints.clone(),
            ..quad_client::command::CommandText::of("mission")
        };
        self.missions.current = first;
        self.submit(
            command,
            text,
            After::Mission(Box::new(mission::Flying::new(plan))),
            to,
        );
    }

    /// The mission's current item (flown from there if the mission is flown).
    fn set_current(&mut self, seq: u16) -> Result<(), String> {
        if seq as usize >= self.missions.items.len() {
            return Err(format!(
                "mission: no item {seq} (of {})",
                self.missions.items.len()
            ));
        }
        self.missions.current = seq;
        if self.flying.is_some() {
            let gcs = Peer {
                addr: self.link.gcs,
                system: 0,
                component: 0,
            };
            self.start_mission(MavCmd::MAV_CMD_DO_SET_MISSION_CURRENT, seq, gcs);
        }
        Ok(())
    }

    fn command_ack(&mut self, command: MavCmd, result: MavResult, to: Peer) {
        *self.answered.entry(format!("{result:?}")).or_default() += 1;
        self.link.send_to(
            to.addr,
            &MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                command,
                result,
                target_system: to.system,
                target_component: to.component,
                ..Default::default()
            }),
        );
    }

    fn note_to(&mut self, to: std::net::SocketAddr, severity: MavSeverity, text: &str) {
        self.notes = self.notes.wrapping_add(1).max(1);
        for m in telemetry::status_text(severity, text, self.notes) {
            self.link.send_to(to, &m);
        }
    }

    /// What a refused command asked for, and why, once: the value and the limit it broke.
    fn refusal(&self, text: &quad_client::command::CommandText, a: &CommandAck) -> String {
        let what = match (text.kind.as_str(), text.target) {
            ("takeoff", Some(t)) => format!("takeoff to {:.2} m", t[2]),
            ("goto", Some(t)) => format!("goto {:.2}, {:.2}, {:.2} m", t[0], t[1], t[2]),
            ("mission", _) => format!("mission of {} waypoints", text.waypoints.len()),
            (k, _) => k.to_string(),
        };
        let mut why = format!("{what} {}", a.text());
        if a.reason == reject::OUTSIDE_FENCE {
            let k = &self.config.gains.commander;
            why += &format!(
                " (x {}..{}, y {}..{}, height {}..{} m)",
                k.fence_min[0],
                k.fence_max[0],
                k.fence_min[1],
                k.fence_max[1],
                k.fence_min[2],
                k.fence_max[2]
            );
        }
        why
    }

    /// A finished request of the worker.
    fn answer(&mut self, a: Answer) {
        match a {
            Answer::Command {
                cmd,
                text,
                after,
                verdict,
                to,
            } => {
                let result = match &verdict {
                    Ok(a) if a.accepted != 0 => {
                        match after {
                            After::Replace if after.replaces(&text) => {
                                self.flying = None;
                                self.offboard = false;
                            }
                            After::Replace => {}
                            After::Mission(f) => {
                                let mut f = *f;
                                f.from_tick = a.header.tick;
                                self.flying = Some(f);
                                self.offboard = false;
                            }
                            After::Keep => {}
                        }
                        MavResult::MAV_RESULT_ACCEPTED
                    }
                    Ok(a) => {
                        let why = self.refusal(&text, a);
                        tracing::info!("mavlink: {why}");
                        self.note_to(to.addr, MavSeverity::MAV_SEVERITY_WARNING, &why);
                        MavResult::MAV_RESULT_DENIED
                    }
                    Err(e) => {
                        tracing::warn!("mavlink: {cmd:?} failed: {e}");
                        MavResult::MAV_RESULT_FAILED
                    }
                };
                if to.system != 0 {
                    self.command_ack(cmd, result, to);
                }
            }
            Answer::Param {
                index,
                value,
                result,
                to,
            } => {
                self.pending.retain(|(i, v)| !(*i == index && *v == value));
                match result {
                    Ok(swaps) => {
                        let set = self.params.override_for(index, value).expect("checked");
                        self.config = self
                            .config
                            .clone()
                            .with_overrides(std::slice::from_ref(&set))
                            .expect("checked");
                        self.params.list[index].value = value;
                        tracing::info!("mavlink: {set} (swapped {})", swaps.join(", "));
                        self.param_value(index, to);
                    }
                    Err(e) => self.refuse_param(index, to, &e),
                }
            }
            Answer::Note(text) => {
                let gcs = self.link.gcs;
                self.note_to(gcs, MavSeverity::MAV_SEVERITY_INFO, &text);
            }
        }
    }

    fn counts(&self) -> serde_json::Value {
        serde_json::json!({
            "link": self.link.counts,
            "commands": self.answered,
            "modes": self.modes,
            "dropped": self.dropped,
            "mission": self.missions.counts,
            "refused_busy": self.worker.refused_busy,
            "targets": self.targets,
            "targets_refused": self.targets_refused,
            "gcs_heartbeats": self.gcs_heartbeats,
            "pings": self.pings,
            "uptime_s": self.started.elapsed().as_secs_f64(),
        })
    }

    /// The counts, into the run folder's mavlink.json (every second and at the end).
    fn write_counts(&self) {
        if let Some(dir) = &self.out {
            let _ = std::fs::write(dir.join("mavlink.json"), self.counts().to_string());
        }
    }
}
