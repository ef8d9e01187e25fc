//! The topic table: every topic of the pipeline with its rate and QoS, and the stage names.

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

/// Processes of the pipeline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u64)]
pub enum Stage {
    Plant = 0,
    Sensors = 1,
    Attitude = 2,
    Heightflow = 3,
    Controller = 4,
    Mixer = 5,
    Recorder = 6,
    Supervisor = 7,
    Monitor = 8,
}

/// Stage names as used on the command line, indexed by `Stage as usize`.
pub const STAGES: [&str; 9] = [
    "plant",
    "sensors",
    "attitude",
    "heightflow",
    "controller",
    "mixer",
    "recorder",
    "supervisor",
    "monitor",
];

impl Stage {
    pub const ALL: [Stage; 9] = [
        Stage::Plant,
        Stage::Sensors,
        Stage::Attitude,
        Stage::Heightflow,
        Stage::Controller,
        Stage::Mixer,
        Stage::Recorder,
        Stage::Supervisor,
        Stage::Monitor,
    ];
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

/// The position of a topic in [`TOPICS`] (for per-topic tables indexed without hashing).
pub fn topic_index(t: &TopicSpec) -> usize {
    TOPICS
        .iter()
        .position(|x| std::ptr::eq(*x, t) || x.name == t.name)
        .expect("every topic is in the table")
}

/// Every topic, in pipeline order.
pub static TOPICS: [&TopicSpec; 15] = [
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
];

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
            $crate::ObserverAck
        )
    };
}

/// Heartbeat period of every stage, in ticks (0.5 s).
pub const HEARTBEAT_TICKS: u64 = 250;
