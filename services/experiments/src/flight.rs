//! A harness loop for the control, height/flow and hover experiments: the same stage code and
//! order as `flightctl::harness::fly`, plus scripted hand-overs of the controller (a fresh
//! controller resumed from the last setpoint with other gains, as the supervisor's hot-swap does)
//! and a per-tick observer. The stack never sees the plant's truth; only the observer does.

use flightctl::harness::{Stack, TickOut};
use ipc_types::*;
use plant::{Frame, Plant, PlantOptions, Profile};
use quad_config::StackConfig;

/// At `at_s` seconds after the vehicle entered HOVER, hand the controller over to `config`.
#[derive(Debug, Clone)]
pub struct Swap {
    pub at_s: f64,
    pub config: StackConfig,
}

/// Why a flight ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum End {
    /// Ran to `max_s` or landed.
    Done,
    /// Wall or ceiling contact.
    Collision,
    /// Hard touchdown or tip-over.
    Crash,
}

/// One tick seen by the observer.
pub struct Tick<'a> {
    pub frame: &'a Frame,
    pub out: &'a TickOut,
    /// Seconds since the vehicle entered HOVER (negative before).
    pub t_hover: f64,
    /// Sim time, s.
    pub t: f64,
}

pub struct Flight {
    pub profile: Profile,
    pub options: PlantOptions,
    pub config: StackConfig,
    /// Longest sim time, s.
    pub max_s: f64,
    pub swaps: Vec<Swap>,
    /// Rotation compensation of the height/flow stage (default: what the config says).
    pub compensation: Option<heightflow::Compensation>,
}

impl Flight {
    pub fn new(profile: Profile, options: PlantOptions, config: StackConfig, max_s: f64) -> Self {
        Flight {
            profile,
            options,
            config,
            max_s,
            swaps: vec![],
            compensation: None,
        }
    }

    /// Flies; `observe` sees every tick. Returns how it ended and the sim time of the end.
    pub fn fly(&self, mut observe: impl FnMut(&Tick)) -> (End, f64) {
        let mut plant = Plant::new(self.profile.clone(), self.options);
        let mut stack = Stack::new(&self.config);
        if let Some(c) = self.compensation {
            stack.heightflow = heightflow::Estimator::new(&self.config).with_compensation(c);
        }
        let max_ticks = (self.max_s / TICK_S).round() as u64;
        let mut hover_tick: Option<u64> = None;
        let mut last_height: Option<HeightEst> = None;
        let mut next_swap = 0;
        let mut last_sp = Setpoint::default();
        loop {
            let frame = *plant.frame();
            let tick = frame.truth.header.tick;
            if let Some(h0) = hover_tick {
                if let Some(s) = self.swaps.get(next_swap) {
                    if (tick - h0) as f64 * TICK_S >= s.at_s {
                        // the controller's state lives in the outputs of the previous tick
                        stack.controller = controller::Controller::resume(
                            &s.config,
                            &last_sp,
                            last_height.as_ref(),
                        );
                        next_swap += 1;
                    }
                }
            }
            let out = stack.step(&frame);
            if let Some(h) = out.height {
                last_height = Some(h);
            }
            if hover_tick.is_none() && out.control.setpoint.phase == phase::HOVER {
                hover_tick = Some(tick);
            }
            let t = tick as f64 * TICK_S;
            let t_hover = hover_tick
                .map(|h0| (tick - h0) as f64 * TICK_S)
                .unwrap_or(-1.0);
            observe(&Tick {
                frame: &frame,
                out: &out,
                t_hover,
                t,
            });
            last_sp = out.control.setpoint;
            let ev = frame.truth.events;
            if plant.ended() || ev & truth_events::END != 0 {
                let end = if ev & truth_events::COLLISION != 0 {
                    End::Collision
                } else {
                    End::Crash
                };
                return (end, t);
            }
            if out.pwm.flags & motor_flags::MISSION_DONE != 0 || tick + 1 >= max_ticks {
                return (End::Done, t);
            }
            plant.step(&out.pwm.pwm);
        }
    }
}
