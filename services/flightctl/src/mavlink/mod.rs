//! The MAVLink bridge: a process of the pipeline (`flightctl run --mavlink udpout:HOST:PORT`
//! starts it, the supervisor restarts and stops it) that shows the vehicle to a ground station
//! and takes its commands, over UDP in MAVLink 2 (common dialect).
//!
//! | file | what |
//! |---|---|
//! | `ned.rs` | the one conversion between the stack's frames and north-east-down |
//! | `link.rs` | the UDP socket, framing, signing and who may talk to the vehicle |
//! | `telemetry.rs` | the messages built from the stack's outputs |
//! | `commands.rs` | COMMAND_LONG and position targets as the commander's commands |
//! | `params.rs` | gains.toml as MAVLink parameters |
//! | `requests.rs` | the thread that carries out commands, parameter sets and the setpoint stream |
//! | `topics.rs` | the stack's topics it reports from |
//!
//! It reads the stack's topics like `flightctl topic` does (no writer waits for it), sends
//! commands through the supervisor like `flightctl cmd` (the one writer of `quad/command`), and
//! sets a parameter by hot-swapping the stages that read it (`flightctl swap --set`).

pub mod commands;
pub mod link;
pub mod ned;
pub mod params;
pub mod requests;
pub mod telemetry;
mod topics;

use ::mavlink::dialects::common::*;
use anyhow::{Context, Result};
use ipc_types::*;
use link::{Incoming, Link};
use params::Params;
use quad_config::StackConfig;
use requests::{Answer, Request, Worker};
use std::net::{IpAddr, SocketAddr};
use std::path::PathBuf;
use std::time::{Duration, Instant};
use telemetry::Latest;
use topics::Topics;

/// `flightctl mavlink`: the bridge process (the supervisor starts it for `run --mavlink`).
#[derive(Debug, Clone, clap::Args)]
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

/// Runs the bridge until SIGTERM.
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
        bridge.step()?;
        if let Some(s) = bridge.latest.setpoint {
            if s.header.tick > last_tick {
                last_tick = s.header.tick;
                rt.stepped(last_tick);
            }
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    bridge.write_counts();
    tracing::info!("mavlink: {}", serde_json::to_string(&bridge.counts())?);
    rt.finish(0)
}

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
    next_slow: Instant,
    next_fast: Instant,
    fast_period: Duration,
    /// Commands answered, by result.
    answered: std::collections::BTreeMap<String, u64>,
    targets: u64,
    targets_refused: u64,
    gcs_heartbeats: u64,
}

impl Bridge {
    fn new(args: &BridgeArgs, config: StackConfig, link: Link) -> Result<Bridge> {
        let m = &config.gains.mavlink;
        let now = Instant::now();
        Ok(Bridge {
            params: Params::of(&config.gains).context("gains.toml as parameters")?,
            pending: Vec::new(),
            worker: Worker::start(
                &args.common.pipeline,
                Duration::from_secs_f64(m.setpoint_timeout_s),
            ),
            topics: Topics::new(&args.common.pipeline),
            latest: Latest::default(),
            geo: ned::Geodetic { origin: m.origin },
            out: args.out.clone(),
            started: now,
            next_slow: now,
            next_fast: now,
            fast_period: Duration::from_secs_f64(1.0 / m.telemetry_hz),
            answered: Default::default(),
            targets: 0,
            targets_refused: 0,
            gcs_heartbeats: 0,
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
        if now >= self.next_slow {
            self.next_slow += Duration::from_secs(1);
            self.link.send(&telemetry::heartbeat(&self.latest));
            self.link.send(&telemetry::sys_status(&self.latest));
            self.link.send(&telemetry::extended_sys_state(&self.latest));
            self.write_counts();
        }
        if now >= self.next_fast {
            self.next_fast = now + self.fast_period;
            for m in self.fast() {
                self.link.send(&m);
            }
        }
        Ok(())
    }

    /// The messages at the telemetry rate.
    fn fast(&self) -> Vec<MavMessage> {
        let l = &self.latest;
        let mut out = Vec::new();
        if let Some(a) = &l.attitude {
            out.push(telemetry::attitude(a));
        }
        if let Some(h) = &l.height {
            out.push(telemetry::local_position(h, l.attitude.as_ref()));
            out.push(telemetry::global_position(
                h,
                l.attitude.as_ref(),
                &self.geo,
            ));
        }
        if let Some(r) = &l.range {
            let hf = &self.config.gains.height_flow;
            out.push(telemetry::distance_sensor(r, [hf.range_min, hf.range_max]));
        }
        if let Some(f) = &l.flow {
            out.push(telemetry::optical_flow(f, l.height.map(|h| h.height)));
        }
        out
    }

    /// A message by its id (MAV_CMD_REQUEST_MESSAGE).
    fn message(&self, id: u32) -> Option<MavMessage> {
        let l = &self.latest;
        Some(match id {
            0 => telemetry::heartbeat(l),
            1 => telemetry::sys_status(l),
            30 => telemetry::attitude(l.attitude.as_ref()?),
            32 => telemetry::local_position(l.height.as_ref()?, l.attitude.as_ref()),
            33 => telemetry::global_position(l.height.as_ref()?, l.attitude.as_ref(), &self.geo),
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

    fn handle(&mut self, m: Incoming) {
        let to = m.from;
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
                    self.link
                        .send_ack_of_number(to, command, MavResult::MAV_RESULT_UNSUPPORTED);
                }
                return;
            }
        };
        match message {
            MavMessage::HEARTBEAT(_) => self.gcs_heartbeats += 1,
            MavMessage::PARAM_REQUEST_LIST(r)
                if self.for_us(r.target_system, r.target_component) =>
            {
                for i in 0..self.params.list.len() {
                    self.param_value(i, to);
                }
            }
            MavMessage::PARAM_REQUEST_READ(r)
                if self.for_us(r.target_system, r.target_component) =>
            {
                let i = if r.param_index >= 0 {
                    Some(r.param_index as usize).filter(|i| *i < self.params.list.len())
                } else {
                    r.param_id.to_str().ok().and_then(|id| self.params.find(id))
                };
                if let Some(i) = i {
                    self.param_value(i, to);
                }
            }
            MavMessage::PARAM_SET(r) if self.for_us(r.target_system, r.target_component) => {
                self.param_set(&r, to)
            }
            MavMessage::COMMAND_LONG(c) if self.for_us(c.target_system, c.target_component) => {
                self.command_long(&c, to)
            }
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(t)
                if self.for_us(t.target_system, t.target_component) =>
            {
                self.targets += 1;
                match commands::of_position_target(&t) {
                    Ok(target) => self.worker.target(target),
                    Err(why) => {
                        self.targets_refused += 1;
                        self.note_to(
                            to,
                            MavSeverity::MAV_SEVERITY_WARNING,
                            &format!("target refused: {why}"),
                        );
                    }
                }
            }
            _ => {}
        }
    }

    fn param_value(&mut self, i: usize, to: SocketAddr) {
        let p = &self.params.list[i];
        let m = MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
            param_value: params::wire(p.value),
            param_count: self.params.list.len() as u16,
            param_index: i as u16,
            param_id: p.id.as_str().into(),
            param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
        });
        self.link.send_to(to, &m);
    }

    fn param_set(&mut self, r: &PARAM_SET_DATA, to: SocketAddr) {
        let Some(i) = r.param_id.to_str().ok().and_then(|id| self.params.find(id)) else {
            self.note_to(to, MavSeverity::MAV_SEVERITY_WARNING, "no such parameter");
            return;
        };
        let value = params::from_wire(r.param_value);
        if params::wire(value) == params::wire(self.params.list[i].value) {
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
    fn refuse_param(&mut self, i: usize, to: SocketAddr, why: &str) {
        tracing::info!("mavlink: {} not set: {why}", self.params.list[i].id);
        let text = format!("{}: {why}", self.params.list[i].id);
        self.note_to(to, MavSeverity::MAV_SEVERITY_WARNING, &text);
        self.param_value(i, to);
    }

    fn command_long(&mut self, c: &COMMAND_LONG_DATA, to: SocketAddr) {
        let origin_alt = self.config.gains.mavlink.origin[2];
        let height = self.config.gains.mission.takeoff_height;
        match commands::of_command_long(c, origin_alt, height) {
            commands::Action::Command(text) => {
                if let Err(Request::Command { cmd, .. }) = self.worker.submit(Request::Command {
                    cmd: c.command,
                    text,
                    to,
                }) {
                    self.command_ack(cmd, MavResult::MAV_RESULT_TEMPORARILY_REJECTED, to);
                }
            }
            commands::Action::Send(id) => match self.message(id) {
                Some(m) => {
                    self.command_ack(c.command, MavResult::MAV_RESULT_ACCEPTED, to);
                    self.link.send_to(to, &m);
                }
                None => self.command_ack(c.command, MavResult::MAV_RESULT_TEMPORARILY_REJECTED, to),
            },
            commands::Action::Refuse(result, _why) => self.command_ack(c.command, result, to),
        }
    }

    fn command_ack(&mut self, command: MavCmd, result: MavResult, to: SocketAddr) {
        *self.answered.entry(format!("{result:?}")).or_default() += 1;
        self.link.send_to(
            to,
            &MavMessage::COMMAND_ACK(COMMAND_ACK_DATA { command, result }),
        );
    }

    fn note_to(&mut self, to: SocketAddr, severity: MavSeverity, text: &str) {
        self.link
            .send_to(to, &telemetry::status_text(severity, text));
    }

    /// A finished request of the worker.
    fn answer(&mut self, a: Answer) {
        match a {
            Answer::Command { cmd, verdict, to } => {
                let result = match &verdict {
                    Ok(a) if a.accepted != 0 => MavResult::MAV_RESULT_ACCEPTED,
                    Ok(a) => {
                        let why = format!("refused: {}", a.text());
                        self.note_to(to, MavSeverity::MAV_SEVERITY_WARNING, &why);
                        MavResult::MAV_RESULT_DENIED
                    }
                    Err(e) => {
                        tracing::warn!("mavlink: {cmd:?} failed: {e}");
                        MavResult::MAV_RESULT_FAILED
                    }
                };
                self.command_ack(cmd, result, to);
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
            "refused_busy": self.worker.refused_busy,
            "targets": self.targets,
            "targets_refused": self.targets_refused,
            "gcs_heartbeats": self.gcs_heartbeats,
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
