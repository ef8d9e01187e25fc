//! The topic table: every topic of the pipeline with its rate and QoS; the stage names; the
//! stages of the stack with the topics each reads and writes.

use crate::*;

/// A topic of the pipeline: one message type, one active writer, a rate and a QoS.
#[derive(Debug)]
pub struct TopicSpec {
    /// iceoryx2 service name (inside the pipeline's `global.prefix` domain).
    pub name: &'static str,
    /// Versioned type name of the payload (see [`Message::versioned_name`]).
    pub type_name: fn() -> &'static str,
    /// ros2msg type name and schema text of the payload (for MCAP).
    pub ros_name: &'static str,
    pub ros2msg: fn() -> String,
    /// Flattened fields (dotted name, kind, word index) of the payload.
    pub flat_fields: fn() -> Vec<(String, crate::schema::FieldKind, usize)>,
    /// Size of the payload in bytes.
    pub size: usize,
    /// Published on ticks `k` with `k % divider == 0`; 0 means event-driven (no fixed rate).
    pub divider: u64,
    /// Stage that writes it (index into [`STAGES`]).
    pub writer: Stage,
    /// Samples kept for late joiners (a restarted stage resumes from its last output).
    pub history: usize,
    /// Largest buffer a subscriber may ask for (observers need more than [`OBSERVER_WINDOW`]).
    pub max_buffer: usize,
    /// Publishers: the active writer plus one for a hot-swap or replay instance.
    pub max_publishers: usize,
    pub max_subscribers: usize,
    pub max_nodes: usize,
}

impl TopicSpec {
    /// Is a sample due at this tick?
    pub fn due(&self, tick: u64) -> bool {
        self.divider != 0 && tick % self.divider == 0
    }
    /// Rate in Hz (0 for event-driven topics).
    pub fn rate_hz(&self) -> f64 {
        if self.divider == 0 {
            0.0
        } else {
            BASE_RATE_HZ as f64 / self.divider as f64
        }
    }
}

/// Declares [`Stage`], [`STAGES`] and [`Stage::ALL`] from one list of variants and names, in
/// the order of their numbers (the number is on the wire: `StageStatus::stage`).
macro_rules! stages {
    ($($variant:ident = $n:literal $name:literal),* $(,)?) => {
        /// Processes of the pipeline.
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
        #[repr(u64)]
        pub enum Stage {
            $($variant = $n),*
        }

        /// Stage names as used on the command line, indexed by `Stage as usize`.
        pub const STAGES: [&str; [$($name),*].len()] = [$($name),*];

        impl Stage {
            pub const ALL: [Stage; STAGES.len()] = [$(Stage::$variant),*];
        }
    };
}

stages! {
    Plant = 0 "plant",
    Sensors = 1 "sensors",
    Attitude = 2 "attitude",
    Heightflow = 3 "heightflow",
    Controller = 4 "controller",
    Mixer = 5 "mixer",
    Recorder = 6 "recorder",
    Supervisor = 7 "supervisor",
    Monitor = 8 "monitor",
    Mavlink = 9 "mavlink",
}

impl Stage {
    pub fn name(self) -> &'static str {
        STAGES[self as usize]
    }
    pub fn from_name(s: &str) -> Option<Stage> {
        Stage::ALL.iter().copied().find(|st| st.name() == s)
    }
}

/// Samples every topic keeps for late joiners (0.256 s at 500 Hz): a stage restarted after its
/// predecessor died gets every input sample since the predecessor's last output and catches up
/// exactly, instead of bridging the gap with one sample (in real time the pipeline moved on).
pub const RESUME_HISTORY: usize = 128;

const fn topic<T: Message>(name: &'static str, divider: u64, writer: Stage) -> TopicSpec {
    TopicSpec {
        name,
        type_name: T::versioned_name,
        ros_name: T::ROS_NAME,
        ros2msg: crate::schema::ros2msg::<T>,
        flat_fields: crate::schema::flat_fields::<T>,
        size: core::mem::size_of::<T>(),
        divider,
        writer,
        history: RESUME_HISTORY,
        max_buffer: 512,
        max_publishers: 2,
        max_subscribers: 10,
        max_nodes: 16,
    }
}

pub static RAW_IMU: TopicSpec = topic::<RawImu>("quad/raw_imu", 1, Stage::Plant);
pub static RANGE: TopicSpec = topic::<Range>("quad/range", 10, Stage::Plant);
pub static FLOW: TopicSpec = topic::<Flow>("quad/flow", 5, Stage::Plant);
pub static TRUTH: TopicSpec = topic::<Truth>("quad/truth", 1, Stage::Plant);
pub static BATTERY: TopicSpec = topic::<Battery>("quad/battery", 5, Stage::Plant);
/// Only on the motor-stand rig.
pub static TACHOMETER: TopicSpec = topic::<Tachometer>("quad/rig/tachometer", 1, Stage::Plant);
pub static IMU: TopicSpec = topic::<ImuCal>("quad/imu", 1, Stage::Sensors);
pub static ATTITUDE: TopicSpec = topic::<AttitudeEst>("quad/attitude", 1, Stage::Attitude);
/// Published on every tick on which range or flow was sampled.
pub static HEIGHT: TopicSpec = topic::<HeightEst>("quad/height", 5, Stage::Heightflow);
pub static SETPOINT: TopicSpec = topic::<Setpoint>("quad/setpoint", 1, Stage::Controller);
pub static ATTITUDE_CMD: TopicSpec =
    topic::<AttitudeCmd>("quad/attitude_cmd", 1, Stage::Controller);
pub static THRUST_MOMENTS: TopicSpec =
    topic::<ThrustMoments>("quad/thrust_moments", 1, Stage::Controller);
pub static MOTOR_PWM: TopicSpec = topic::<MotorPwm>("quad/motor_pwm", 1, Stage::Mixer);
pub static STAGE_STATUS: TopicSpec = TopicSpec {
    max_publishers: 16,
    max_subscribers: 16,
    max_nodes: 32,
    ..topic::<StageStatus>("quad/lifecycle", 0, Stage::Supervisor)
};
pub static OBSERVER_ACK: TopicSpec = topic::<ObserverAck>("quad/observer_ack", 0, Stage::Monitor);
/// Commands from outside, through the supervisor (its one writer); the controller reads them.
pub static COMMAND: TopicSpec = topic::<Command>("quad/command", 0, Stage::Supervisor);
/// The commander's answer to each command.
pub static COMMAND_ACK: TopicSpec = topic::<CommandAck>("quad/command_ack", 0, Stage::Controller);

/// The position of a topic in [`TOPICS`] (for per-topic tables indexed without hashing).
pub fn topic_index(t: &TopicSpec) -> usize {
    TOPICS
        .iter()
        .position(|x| std::ptr::eq(*x, t) || x.name == t.name)
        .expect("every topic is in the table")
}

/// Every topic, in pipeline order.
pub static TOPICS: [&TopicSpec; 17] = [
    &RAW_IMU,
    &RANGE,
    &FLOW,
    &TRUTH,
    &BATTERY,
    &TACHOMETER,
    &IMU,
    &ATTITUDE,
    &HEIGHT,
    &SETPOINT,
    &ATTITUDE_CMD,
    &THRUST_MOMENTS,
    &MOTOR_PWM,
    &STAGE_STATUS,
    &OBSERVER_ACK,
    &COMMAND,
    &COMMAND_ACK,
];

/// A stage of the stack (one `quad-stage` process): the topics it reads and writes.
#[derive(Debug)]
pub struct StageSpec {
    pub stage: Stage,
    /// The input it steps on: one step per sample, in tick order.
    pub primary: &'static TopicSpec,
    /// Inputs joined with the primary sample's tick: in lockstep the sample of that tick where
    /// one is due (the step waits for it), in real time the newest one up to that tick.
    pub secondary: &'static [&'static TopicSpec],
    /// Real time only: inputs read as they come, outside the join (the mixer's failsafe levels
    /// out on the attitude estimate; the raw IMU is its clock, taken last, so that no estimate
    /// is newer than the clock).
    pub realtime: &'static [&'static TopicSpec],
    /// Outputs, in the order a step publishes them (the controller's last is the mixer's input,
    /// so that everything else of its tick is out first). The first is the stage's state: what
    /// a restarted instance resumes from and what a hot-swap shadow compares.
    pub outputs: &'static [&'static TopicSpec],
    /// Commands it takes in both clocks, each applied on the first step at or after its apply
    /// tick, and its answers to them (the controller's commander): `(commands, acks)`.
    pub commands: Option<(&'static TopicSpec, &'static TopicSpec)>,
}

impl StageSpec {
    pub fn name(&self) -> &'static str {
        self.stage.name()
    }
    /// The state output (see [`StageSpec::outputs`]).
    pub fn state(&self) -> &'static TopicSpec {
        self.outputs[0]
    }
    /// Whether `input` is written by a stage of the stack that steps on the same primary input
    /// as this one: its sample of a tick is computed beside this stage's step and may come
    /// after the primary sample (the controller's height, from heightflow; both step on the
    /// attitude estimate). Every other input's sample of a tick comes before the primary's.
    pub fn beside(&self, input: &TopicSpec) -> bool {
        STACK.iter().any(|s| {
            s.primary.name == self.primary.name && s.outputs.iter().any(|o| o.name == input.name)
        })
    }
}

/// The stages of the stack, in pipeline order: the processes `flightctl run` spawns between the
/// plant's sensors and its motors, and the stages `quad-stage` runs.
pub static STACK: [StageSpec; 5] = [
    StageSpec {
        stage: Stage::Sensors,
        primary: &RAW_IMU,
        secondary: &[],
        realtime: &[],
        outputs: &[&IMU],
        commands: None,
    },
    StageSpec {
        stage: Stage::Attitude,
        primary: &IMU,
        secondary: &[],
        realtime: &[],
        outputs: &[&ATTITUDE],
        commands: None,
    },
    StageSpec {
        stage: Stage::Heightflow,
        primary: &ATTITUDE,
        secondary: &[&RANGE, &FLOW],
        realtime: &[],
        outputs: &[&HEIGHT],
        commands: None,
    },
    StageSpec {
        stage: Stage::Controller,
        primary: &ATTITUDE,
        secondary: &[&HEIGHT, &BATTERY],
        realtime: &[],
        outputs: &[&SETPOINT, &ATTITUDE_CMD, &THRUST_MOMENTS],
        commands: Some((&COMMAND, &COMMAND_ACK)),
    },
    StageSpec {
        stage: Stage::Mixer,
        primary: &THRUST_MOMENTS,
        secondary: &[&BATTERY],
        realtime: &[&ATTITUDE, &RAW_IMU],
        outputs: &[&MOTOR_PWM],
        commands: None,
    },
];

/// The stack's entry of `stage`, if it is a stage of the stack.
pub fn stack_stage(stage: Stage) -> Option<&'static StageSpec> {
    STACK.iter().find(|s| s.stage == stage)
}

/// The stack's names, comma-separated (for messages that list them).
pub fn stack_names() -> String {
    STACK
        .iter()
        .map(|s| s.name())
        .collect::<Vec<_>>()
        .join(", ")
}

/// Every topic a stage of the stack reads or writes, each once, in [`TOPICS`] order.
pub fn stack_topics() -> Vec<&'static TopicSpec> {
    let used = |t: &TopicSpec| {
        STACK.iter().any(|s| {
            [s.primary]
                .iter()
                .chain(s.secondary)
                .chain(s.realtime)
                .chain(s.outputs)
                .chain(s.commands.iter().flat_map(|(c, a)| [c, a]))
                .any(|x| x.name == t.name)
        })
    };
    TOPICS.iter().copied().filter(|t| used(t)).collect()
}

/// Calls `$m!(Type, ...)` with the message type of every topic of [`TOPICS`], in its order (as
/// paths). Code that needs one typed thing per topic (the recorder's subscribers and decoder, the
/// replay's publishers) builds it from this list, so that no topic can be left out of it.
#[macro_export]
macro_rules! with_message_types {
    ($m:ident) => {
        $m!(
            $crate::RawImu,
            $crate::Range,
            $crate::Flow,
            $crate::Truth,
            $crate::Battery,
            $crate::Tachometer,
            $crate::ImuCal,
            $crate::AttitudeEst,
            $crate::HeightEst,
            $crate::Setpoint,
            $crate::AttitudeCmd,
            $crate::ThrustMoments,
            $crate::MotorPwm,
            $crate::StageStatus,
            $crate::ObserverAck,
            $crate::Command,
            $crate::CommandAck
        )
    };
}

/// Heartbeat period of every stage, in ticks (0.5 s).
pub const HEARTBEAT_TICKS: u64 = 250;
