//! What each stage of the stack does in the shell ([`crate::shell`]): its library's state, how
//! its joined inputs map to the library's `step`, and how the result maps to its outputs.

use crate::shell::{valid, Samples, StageLogic, StateOf, HISTORY};
use ipc_types::*;
use quad_config::StackConfig;
use runtime::{Pending, Runtime};

/// The stack's entry of `stage` (every stage with a logic here has one: see the tests).
fn spec_of(stage: Stage) -> &'static StageSpec {
    stack_stage(stage).expect("a stage of the stack")
}

/// The last output again, stamped with `header` (a default output before the first).
fn held<O: Message>(last: Option<O>, header: &Header) -> O {
    let mut o = last.unwrap_or_default();
    *o.header_mut() = *header;
    o
}

/// The library of a stage with one input and one output per sample.
pub trait OneToOne {
    const STAGE: Stage;
    type In: Message;
    type Out: Message;
    fn fresh(cfg: &StackConfig) -> Self;
    fn from_last(cfg: &StackConfig, last: &Self::Out) -> Self;
    fn step(&mut self, m: &Self::In) -> Self::Out;
}

impl OneToOne for sensors::Frontend {
    const STAGE: Stage = Stage::Sensors;
    type In = RawImu;
    type Out = ImuCal;
    fn fresh(cfg: &StackConfig) -> Self {
        sensors::Frontend::new(cfg)
    }
    fn from_last(cfg: &StackConfig, last: &ImuCal) -> Self {
        sensors::Frontend::resume(cfg, last)
    }
    fn step(&mut self, m: &RawImu) -> ImuCal {
        sensors::Frontend::step(self, m)
    }
}

impl OneToOne for attitude::Estimator {
    const STAGE: Stage = Stage::Attitude;
    type In = ImuCal;
    type Out = AttitudeEst;
    fn fresh(cfg: &StackConfig) -> Self {
        attitude::Estimator::new(cfg)
    }
    fn from_last(cfg: &StackConfig, last: &AttitudeEst) -> Self {
        attitude::Estimator::resume(cfg, last)
    }
    fn step(&mut self, m: &ImuCal) -> AttitudeEst {
        attitude::Estimator::step(self, m)
    }
}

/// Sensors and attitude: one output per input sample. A sample that fails validation is
/// answered with the last output (this tick's stamp), so that the pipeline keeps its rate and
/// the consumer holds its state.
pub struct Single<'a, L: OneToOne> {
    cfg: &'a StackConfig,
    last: Option<L::Out>,
}

impl<'a, L: OneToOne> Single<'a, L> {
    pub fn new(cfg: &'a StackConfig) -> Self {
        Single { cfg, last: None }
    }
}

impl<L: OneToOne> StageLogic for Single<'_, L> {
    type Primary = L::In;
    type Joined = ();
    type Extra = ();
    type Out = (L::Out,);
    type Library = L;
    fn spec() -> &'static StageSpec {
        spec_of(L::STAGE)
    }
    fn fresh(&mut self) -> L {
        L::fresh(self.cfg)
    }
    fn resume(&mut self, last: &L::Out, _: &()) -> L {
        self.last = Some(*last);
        L::from_last(self.cfg, last)
    }
    fn step(&mut self, lib: &mut L, m: &L::In, _: ()) -> Option<(L::Out,)> {
        let o = lib.step(m);
        self.last = Some(o);
        Some((o,))
    }
    fn reject(&mut self, _: &mut L, m: &L::In, _: ()) -> Option<(L::Out,)> {
        let o = held(self.last, m.header());
        self.last = Some(o);
        Some((o,))
    }
}

/// Heightflow: steps on the attitude estimate with the range and flow samples of its tick; a
/// height on the ticks where one is due. A poisoned estimate is skipped (no height that tick).
pub struct Heightflow<'a> {
    pub cfg: &'a StackConfig,
}

impl StageLogic for Heightflow<'_> {
    type Primary = AttitudeEst;
    type Joined = (Range, Flow);
    type Extra = ();
    type Out = (HeightEst,);
    type Library = heightflow::Estimator;
    fn spec() -> &'static StageSpec {
        spec_of(Stage::Heightflow)
    }
    fn fresh(&mut self) -> heightflow::Estimator {
        heightflow::Estimator::new(self.cfg)
    }
    fn resume(&mut self, last: &HeightEst, _: &Samples<(Range, Flow)>) -> heightflow::Estimator {
        heightflow::Estimator::resume(self.cfg, last)
    }
    fn step(
        &mut self,
        e: &mut heightflow::Estimator,
        a: &AttitudeEst,
        (r, f): Samples<(Range, Flow)>,
    ) -> Option<(HeightEst,)> {
        e.step(a, r.as_ref(), f.as_ref()).map(|h| (h,))
    }
    fn reject(
        &mut self,
        _: &mut heightflow::Estimator,
        _: &AttitudeEst,
        _: Samples<(Range, Flow)>,
    ) -> Option<(HeightEst,)> {
        None
    }
}

/// The controller: steps on the attitude estimate with the height and battery samples of its
/// tick, and resumes with the last height too. A poisoned estimate is answered with the last
/// command (this tick's stamp). A landing the commander decides on by itself is announced once.
pub struct Controller<'a> {
    cfg: &'a StackConfig,
    /// The last output of this instance (what a poisoned estimate is answered with).
    last: Option<controller::Output>,
    /// The reason the commander is landing, as last announced (a change is a lifecycle event).
    reason: u64,
}

impl<'a> Controller<'a> {
    pub fn new(cfg: &'a StackConfig) -> Self {
        Controller {
            cfg,
            last: None,
            reason: land_reason::MISSION,
        }
    }
    fn out(&mut self, o: controller::Output) -> (Setpoint, AttitudeCmd, ThrustMoments) {
        self.last = Some(o);
        (o.setpoint, o.attitude_cmd, o.thrust_moments)
    }
}

impl StageLogic for Controller<'_> {
    type Primary = AttitudeEst;
    type Joined = (HeightEst, Battery);
    type Extra = ();
    type Out = (Setpoint, AttitudeCmd, ThrustMoments);
    type Library = controller::Controller;
    fn spec() -> &'static StageSpec {
        spec_of(Stage::Controller)
    }
    fn fresh(&mut self) -> controller::Controller {
        controller::Controller::new(self.cfg)
    }
    fn resume(
        &mut self,
        last: &Setpoint,
        (height, _): &Samples<(HeightEst, Battery)>,
    ) -> controller::Controller {
        self.reason = last.land_reason;
        controller::Controller::resume(self.cfg, last, height.as_ref())
    }
    /// The old instance's last height at `j` must be at hand too: the sample of the last tick
    /// `<= j` on which a height was due (the old instance's output of `j` can arrive after the
    /// heights were drained: resuming from an older height would put the shadow off the old
    /// instance for good).
    fn can_start(
        j: u64,
        a: &Pending<AttitudeEst>,
        (h, b): &(Pending<HeightEst>, Pending<Battery>),
    ) -> bool {
        let due = (0..=j)
            .rev()
            .find(|t| HeightEst::TOPIC.due(*t))
            .unwrap_or(0);
        a.front_tick().is_some_and(|f| f <= j + 1)
            && h.front_tick().is_some_and(|f| f <= j)
            && h.back_tick().is_some_and(|b| b >= due)
            && b.front_tick().is_some_and(|f| f <= j + 1)
    }
    fn step(
        &mut self,
        c: &mut controller::Controller,
        a: &AttitudeEst,
        (h, b): Samples<(HeightEst, Battery)>,
    ) -> Option<StateOutputs> {
        let o = c.step(a, h.as_ref(), b.as_ref());
        Some(self.out(o))
    }
    fn command(
        &mut self,
        c: &mut controller::Controller,
        cmd: &Command,
        tick: u64,
    ) -> Option<CommandAck> {
        c.command(cmd, tick)
    }
    fn reject(
        &mut self,
        _: &mut controller::Controller,
        a: &AttitudeEst,
        _: Samples<(HeightEst, Battery)>,
    ) -> Option<StateOutputs> {
        let mut o = self.last.unwrap_or_default();
        o.setpoint.header = a.header;
        o.attitude_cmd.header = a.header;
        o.thrust_moments.header = a.header;
        Some(self.out(o))
    }
    fn announce(&mut self, rt: &mut Runtime, (sp, _, _): &StateOutputs) {
        if sp.land_reason != self.reason {
            self.reason = sp.land_reason;
            announce_landing(rt, sp);
        }
    }
}

/// The controller's outputs.
type StateOutputs = (Setpoint, AttitudeCmd, ThrustMoments);

/// A landing the commander decided on by itself, on the lifecycle topic (and in the log).
fn announce_landing(rt: &mut Runtime, sp: &Setpoint) {
    let (event, why) = match sp.land_reason {
        land_reason::LOW_BATTERY => (
            lifecycle::LOW_BATTERY,
            format!("landing: battery at {:.2} V", sp.battery_v),
        ),
        land_reason::FLOW_LOST => (
            lifecycle::FLOW_LOST,
            "landing: optical flow lost".to_string(),
        ),
        _ => return,
    };
    tracing::warn!("controller: {why} (tick {})", sp.header.tick);
    rt.lifecycle(event, sp.header.tick as i64, &why);
}

/// The mixer: steps on the command with the battery sample of its tick. A poisoned command is
/// stepped too (the library holds its last good output, flagged). In real time its failsafe
/// takes every attitude estimate and raw IMU sample: the newest raw IMU tick is its clock, and
/// when commands stop coming it levels out and descends, then stops the motors.
pub struct Mixer<'a> {
    cfg: &'a StackConfig,
    /// The newest valid attitude estimate (what the failsafe levels out on).
    att: Option<AttitudeEst>,
    /// This turn's valid estimates and raw IMU samples.
    atts: Vec<AttitudeEst>,
    raws: Vec<RawImu>,
    /// The failsafe state, as last announced.
    mode: mixer::Failsafe,
}

impl<'a> Mixer<'a> {
    pub fn new(cfg: &'a StackConfig) -> Self {
        Mixer {
            cfg,
            att: None,
            atts: Vec::new(),
            raws: Vec::new(),
            mode: mixer::Failsafe::Hold,
        }
    }
}

impl StageLogic for Mixer<'_> {
    type Primary = ThrustMoments;
    type Joined = (Battery,);
    type Extra = (AttitudeEst, RawImu);
    type Out = (MotorPwm,);
    type Library = mixer::Mixer;
    fn spec() -> &'static StageSpec {
        spec_of(Stage::Mixer)
    }
    /// The clock is the newest raw IMU tick: past samples are no clock.
    fn history(topic: &TopicSpec) -> usize {
        if topic.name == RAW_IMU.name {
            0
        } else {
            HISTORY
        }
    }
    fn fresh(&mut self) -> mixer::Mixer {
        mixer::Mixer::new(self.cfg)
    }
    fn resume(&mut self, last: &MotorPwm, _: &Samples<(Battery,)>) -> mixer::Mixer {
        mixer::Mixer::resume(self.cfg, last)
    }
    fn step(
        &mut self,
        m: &mut mixer::Mixer,
        c: &ThrustMoments,
        (b,): Samples<(Battery,)>,
    ) -> Option<(MotorPwm,)> {
        Some((m.step(c, b.as_ref()),))
    }
    fn reject(
        &mut self,
        m: &mut mixer::Mixer,
        c: &ThrustMoments,
        b: Samples<(Battery,)>,
    ) -> Option<(MotorPwm,)> {
        self.step(m, c, b)
    }
    fn observe(&mut self, rt: &mut Runtime, (atts, raws): (Vec<AttitudeEst>, Vec<RawImu>)) {
        self.atts = atts.into_iter().filter(|a| valid(rt, a)).collect();
        if let Some(a) = self.atts.last() {
            self.att = Some(*a);
        }
        self.raws = raws;
    }
    /// The failsafe's fallback attitude: raw gyro first (the estimates look their tick up).
    fn before_steps(&mut self, m: &mut mixer::Mixer) {
        self.raws.iter().for_each(|r| m.observe_gyro(r));
        self.atts.iter().for_each(|a| m.observe_attitude(a));
    }
    fn after_steps(
        &mut self,
        rt: &mut Runtime,
        m: &mut mixer::Mixer,
        (out,): &mut <(MotorPwm,) as crate::io::Outputs>::Ports,
    ) -> anyhow::Result<()> {
        let Some(now) = self.raws.last().map(|c| c.header.tick) else {
            return Ok(());
        };
        let state = if m.flying() {
            m.failsafe_state(now)
        } else {
            mixer::Failsafe::Hold
        };
        if state != self.mode {
            tracing::warn!("mixer: failsafe {:?} -> {state:?} at tick {now}", self.mode);
            rt.lifecycle(
                lifecycle::FAILSAFE,
                0,
                &format!("{state:?} (commands stale)"),
            );
            self.mode = state;
        }
        if let Some(o) = m.failsafe(now, self.att.as_ref()) {
            out.publish(o)?;
        }
        Ok(())
    }
}

/// The `constant` test stage: in the mixer's place, it answers every raw IMU tick with one PWM.
pub static CONSTANT: StageSpec = StageSpec {
    stage: Stage::Mixer,
    primary: &RAW_IMU,
    secondary: &[],
    realtime: &[],
    outputs: &[&MOTOR_PWM],
    commands: None,
};

pub struct Constant {
    pub pwm: f64,
    last: Option<MotorPwm>,
}

impl Constant {
    pub fn new(pwm: f64) -> Self {
        Constant { pwm, last: None }
    }
}

impl StageLogic for Constant {
    type Primary = RawImu;
    type Joined = ();
    type Extra = ();
    type Out = (MotorPwm,);
    type Library = ();
    fn spec() -> &'static StageSpec {
        &CONSTANT
    }
    fn fresh(&mut self) {}
    fn resume(&mut self, last: &StateOf<Self>, _: &()) {
        self.last = Some(*last);
    }
    fn step(&mut self, _: &mut (), m: &RawImu, _: ()) -> Option<(MotorPwm,)> {
        let o = MotorPwm {
            header: m.header,
            pwm: [self.pwm; 4],
            ..Default::default()
        };
        self.last = Some(o);
        Some((o,))
    }
    fn reject(&mut self, _: &mut (), m: &RawImu, _: ()) -> Option<(MotorPwm,)> {
        let o = held(self.last, &m.header);
        self.last = Some(o);
        Some((o,))
    }
}

/// Something done with a stage's logic, whatever its type: running it ([`crate::shell::run`]),
/// or checking it against the table.
pub trait WithLogic {
    type R;
    fn with<L: StageLogic>(self, logic: L) -> Self::R;
}

/// Hands the logic of the stack's stage `stage` to `w`; none for a stage without one.
pub fn stage_logic<W: WithLogic>(stage: Stage, cfg: &StackConfig, w: W) -> Option<W::R> {
    Some(match stage {
        Stage::Sensors => w.with(Single::<sensors::Frontend>::new(cfg)),
        Stage::Attitude => w.with(Single::<attitude::Estimator>::new(cfg)),
        Stage::Heightflow => w.with(Heightflow { cfg }),
        Stage::Controller => w.with(Controller::new(cfg)),
        Stage::Mixer => w.with(Mixer::new(cfg)),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shell::check;

    struct Check;
    impl WithLogic for Check {
        type R = anyhow::Result<Stage>;
        fn with<L: StageLogic>(self, _: L) -> anyhow::Result<Stage> {
            check::<L>()?;
            Ok(L::spec().stage)
        }
    }

    /// Every stage of the stack table has a logic whose types are its entry, topic for topic.
    #[test]
    fn every_stage_of_the_table_has_its_logic() {
        let cfg = StackConfig::load_dir(&StackConfig::default_dir()).unwrap();
        for s in STACK.iter() {
            let got = stage_logic(s.stage, &cfg, Check)
                .unwrap_or_else(|| panic!("{}: no logic", s.name()))
                .unwrap();
            assert_eq!(got, s.stage);
        }
        assert!(stage_logic(Stage::Plant, &cfg, Check).is_none());
        assert_eq!(Check.with(Constant::new(1.0)).unwrap(), Stage::Mixer);
    }
}
