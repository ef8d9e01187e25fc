//! In-process harness: the plant library and every stage library wired in one process, in the
//! same order and with the same inputs as the multi-process lockstep pipeline, so that both give
//! bit-identical trajectories. Used by tests, sweeps and tuning.

use crate::trace::Trace;
use ipc_types::*;
use plant::{Frame, Plant, PlantOptions, Profile};
use quad_config::StackConfig;

/// The five stages of the stack.
#[derive(Debug, Clone)]
pub struct Stack {
    pub sensors: sensors::Frontend,
    pub attitude: attitude::Estimator,
    pub heightflow: heightflow::Estimator,
    pub controller: controller::Controller,
    pub mixer: mixer::Mixer,
}

/// What the stack published for one tick.
#[derive(Debug, Clone, Copy, Default)]
pub struct TickOut {
    pub imu: ImuCal,
    pub attitude: AttitudeEst,
    pub height: Option<HeightEst>,
    pub control: controller::Output,
    pub pwm: MotorPwm,
}

impl Stack {
    pub fn new(cfg: &StackConfig) -> Stack {
        Stack {
            sensors: sensors::Frontend::new(cfg),
            attitude: attitude::Estimator::new(cfg),
            heightflow: heightflow::Estimator::new(cfg),
            controller: controller::Controller::new(cfg),
            mixer: mixer::Mixer::new(cfg),
        }
    }

    pub fn step(&mut self, f: &Frame) -> TickOut {
        let imu = self.sensors.step(&f.imu);
        let attitude = self.attitude.step(&imu);
        let height = self
            .heightflow
            .step(&attitude, f.range.as_ref(), f.flow.as_ref());
        let control = self
            .controller
            .step(&attitude, height.as_ref(), f.battery.as_ref());
        let pwm = self.mixer.step(&control.thrust_moments, f.battery.as_ref());
        TickOut {
            imu,
            attitude,
            height,
            control,
            pwm,
        }
    }
}

/// A run of the harness.
pub struct RunSpec {
    pub profile: Profile,
    pub options: PlantOptions,
    pub config: StackConfig,
    /// Upper bound on ticks (the run ends earlier on landing, collision or crash).
    pub max_ticks: u64,
}

/// Flies a mission in-process, calling `on_tick` for every tick; returns the full trace.
pub fn fly(spec: &RunSpec, mut on_tick: impl FnMut(&Frame, &TickOut)) -> Trace {
    let mut trace = Trace::default();
    fly_with(spec, |f, o| {
        on_tick(f, o);
        trace.push_tick(f, o);
    });
    trace
}

/// Flies a mission in-process like [`fly`], but scores it as it flies ([`crate::trace::Online`],
/// the monitor's scorer) instead of keeping the trace: for sweeps and `flightctl sim`, where a
/// trace of every tick (~1.2 kB per tick) cost more than the flight (page faults and copies
/// were a third of the harness's time). `on_tick` sees every tick as in [`fly`].
pub fn fly_scored(
    spec: &RunSpec,
    mut on_tick: impl FnMut(&Frame, &TickOut),
) -> crate::trace::Metrics {
    let mut score = crate::trace::Online::in_order();
    fly_with(spec, |f, o| {
        on_tick(f, o);
        score.attitude(&o.attitude);
        if let Some(h) = &o.height {
            score.height(h);
        }
        score.setpoint(&o.control.setpoint);
        score.motor(&o.pwm);
        score.truth(&f.truth);
    });
    score.finish()
}

/// The harness loop itself: plant and stack in pipeline order until the mission ends.
fn fly_with(spec: &RunSpec, mut on_tick: impl FnMut(&Frame, &TickOut)) {
    let mut plant = Plant::new(spec.profile.clone(), spec.options);
    let mut stack = Stack::new(&spec.config);
    loop {
        let frame = plant.frame();
        let out = stack.step(frame);
        on_tick(frame, &out);
        if plant.ended()
            || out.pwm.flags & motor_flags::MISSION_DONE != 0
            || plant.tick() + 1 >= spec.max_ticks
        {
            break;
        }
        plant.step(&out.pwm.pwm);
    }
}
