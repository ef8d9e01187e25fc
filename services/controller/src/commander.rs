//! The commander's answers to commands ([`Controller::command`]) and the motion of the setpoint
//! towards its target ([`Controller::guide`]): a go-to moves the setpoint at its speed, a
//! velocity command moves it at that velocity until its time is up, a mission goes from
//! waypoint to waypoint and holds at each once the estimate is within `reach_m` of it. All of
//! it lives in the [`Setpoint`], so a restarted controller carries on from its last one.

use super::Controller;
use ipc_types::*;

/// A rejection for `why`.
fn refused(why: u64) -> Result<(), u64> {
    Err(why)
}

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// Where a setpoint at `here` moving at `v` comes to rest when it brakes along the guide's
/// profile (at half of `accel`, see [`Controller::guide`]).
fn stopping_point(here: [f64; 3], v: [f64; 3], accel: f64) -> [f64; 3] {
    let speed = norm(v);
    std::array::from_fn(|i| here[i] + v[i] * speed / accel)
}

impl Controller {
    /// The mission of the configuration (`mission.waypoints`) into the setpoint.
    pub(super) fn load_configured_mission(&mut self) {
        let rows = self.cfg.gains.mission.waypoints.clone();
        let sp = &mut self.sp;
        sp.mission_len = rows.len().min(MAX_WAYPOINTS) as u64;
        for (i, w) in rows.iter().take(MAX_WAYPOINTS).enumerate() {
            sp.wp_x[i] = w[0];
            sp.wp_y[i] = w[1];
            sp.wp_z[i] = w[2];
            sp.wp_yaw[i] = w[3].to_radians();
            sp.wp_hold[i] = w[4];
        }
    }

    /// Whether the vehicle is in the air under the commander's control (taking off or
    /// hovering; not landing).
    fn airborne(&self) -> bool {
        matches!(self.sp.phase, phase::TAKE_OFF | phase::HOVER)
    }

    /// Applies command `c` on tick `tick` (before that tick's step): accepted, or refused for a
    /// reason, in the returned ack. A command of an id already applied (`last_command`: a
    /// restarted or swapped-in controller seeing its predecessor's) returns `None`.
    pub fn command(&mut self, c: &Command, tick: u64) -> Option<CommandAck> {
        if c.id <= self.sp.last_command {
            return None;
        }
        self.sp.last_command = c.id;
        let result = if c.validate().is_err() {
            refused(reject::BAD_VALUE)
        } else {
            self.apply(c, tick)
        };
        Some(CommandAck {
            header: Header::at(tick),
            id: c.id,
            kind: c.kind,
            accepted: result.is_ok() as u64,
            reason: result.err().unwrap_or(reject::NONE),
            apply_tick: c.apply_tick,
        })
    }

    fn apply(&mut self, c: &Command, tick: u64) -> Result<(), u64> {
        use command_kind::*;
        if !(ARM..=MISSION).contains(&c.kind) {
            return refused(reject::UNKNOWN);
        }
        let p = self.sp.phase;
        if p == phase::WAIT_CAL {
            return refused(reject::NOT_CALIBRATED);
        }
        if p == phase::LANDED {
            return refused(reject::DONE);
        }
        // a landing the commander decided on itself is not overridden
        if p == phase::LAND && self.sp.land_reason != land_reason::MISSION && c.kind != LAND {
            return refused(reject::LANDING);
        }
        let k = self.cfg.gains.commander.clone();
        let speed = match c.speed {
            s if s == 0.0 => k.speed,
            s if s > 0.0 && s <= k.max_speed => s,
            _ => return refused(reject::BAD_VALUE),
        };
        let ground = matches!(p, phase::IDLE | phase::ARMED | phase::SPIN_UP);
        match c.kind {
            ARM => match p {
                phase::IDLE => self.enter(phase::ARMED, tick),
                phase::ARMED | phase::SPIN_UP => {}
                _ => return refused(reject::FLYING),
            },
            DISARM => match p {
                phase::IDLE | phase::ARMED | phase::SPIN_UP => self.enter(phase::IDLE, tick),
                _ => return refused(reject::FLYING),
            },
            TAKEOFF => {
                if !ground {
                    return refused(reject::FLYING);
                }
                let h = c.target[2];
                if !(h > 0.0 && k.inside([self.sp.position[0], self.sp.position[1], h])) {
                    return refused(reject::OUTSIDE_FENCE);
                }
                self.sp.mode = mode::COMMANDED;
                self.sp.mission_len = 0;
                self.sp.target = [self.sp.position[0], self.sp.position[1], h];
                self.sp.speed = speed;
                // from idle the motors spin up first; armed, they already turn
                let next = if p == phase::ARMED {
                    phase::TAKE_OFF
                } else {
                    phase::SPIN_UP
                };
                self.enter(next, tick);
            }
            LAND => match p {
                phase::LAND => {}
                phase::TAKE_OFF | phase::HOVER => {
                    self.sp.mode = mode::COMMANDED;
                    self.sp.velocity_until = 0;
                    let h = self.height.map(|h| h.height).unwrap_or(self.sp.height);
                    self.land_from(tick, h);
                }
                _ => return refused(reject::NOT_FLYING),
            },
            HOLD | GOTO | VELOCITY | MISSION => {
                if !self.airborne() {
                    return refused(reject::NOT_FLYING);
                }
                let here = [self.sp.position[0], self.sp.position[1], self.sp.height];
                let target = match c.kind {
                    // where the setpoint stops from its speed: a hold brakes there
                    HOLD => stopping_point(here, self.sp.guide_v, k.accel),
                    GOTO => c.target,
                    _ => here,
                };
                if !k.inside(target) {
                    return refused(reject::OUTSIDE_FENCE);
                }
                let mut velocity = [0.0; 3];
                let mut until = 0;
                if c.kind == VELOCITY {
                    let v = c.velocity;
                    if norm(v) > k.max_speed
                        || !(c.duration_s > 0.0 && c.duration_s <= k.max_duration_s)
                        || c.frame > frame::BODY
                    {
                        return refused(reject::BAD_VALUE);
                    }
                    velocity = if c.frame == frame::BODY {
                        let (s, co) = self.sp.yaw.sin_cos();
                        [co * v[0] - s * v[1], s * v[0] + co * v[1], v[2]]
                    } else {
                        v
                    };
                    until = tick + (c.duration_s / TICK_S).round() as u64;
                }
                let mut mission_len = 0;
                if c.kind == MISSION {
                    let n = c.count as usize;
                    if n == 0 || n > MAX_WAYPOINTS || c.wp_hold.iter().any(|h| *h < 0.0) {
                        return refused(reject::BAD_VALUE);
                    }
                    if (0..n).any(|i| !k.inside([c.wp_x[i], c.wp_y[i], c.wp_z[i]])) {
                        return refused(reject::OUTSIDE_FENCE);
                    }
                    mission_len = n as u64;
                }
                let sp = &mut self.sp;
                sp.mode = mode::COMMANDED;
                sp.target = target;
                sp.speed = speed;
                sp.velocity = velocity;
                sp.velocity_until = until;
                sp.mission_len = mission_len;
                sp.mission_index = 0;
                sp.mission_reached = 0;
                if c.kind == MISSION {
                    (sp.wp_x, sp.wp_y, sp.wp_z) = (c.wp_x, c.wp_y, c.wp_z);
                    (sp.wp_yaw, sp.wp_hold) = (c.wp_yaw, c.wp_hold);
                    sp.yaw = sp.wp_yaw[0];
                }
                if c.kind == GOTO && c.yaw_set == 1 {
                    sp.yaw = c.yaw;
                }
                if p == phase::TAKE_OFF {
                    // the climb ends here: the setpoint goes on from the height it has reached
                    self.enter(phase::HOVER, tick);
                }
            }
            _ => unreachable!("kinds checked above"),
        }
        Ok(())
    }

    /// In the hover: moves the setpoint one tick towards its target (a mission's waypoint, a
    /// go-to's target) or at a velocity command's velocity, speeding up and slowing down at
    /// `commander.accel` (stopping on the target), and advances the mission once a waypoint is
    /// reached and held. Returns the setpoint's velocity (m/s) and acceleration (m/s²), world
    /// frame: the feed-forward of the velocity loop. `est`: the estimated position (x, y,
    /// height), if any.
    pub(super) fn guide(&mut self, tick: u64, est: Option<[f64; 3]>) -> ([f64; 3], [f64; 3]) {
        let k = &self.cfg.gains.commander;
        let (reach, accel) = (k.reach_m, k.accel);
        let sp = &mut self.sp;
        let v_before = sp.guide_v;
        let here = [sp.position[0], sp.position[1], sp.height];
        let commanded = sp.velocity_until > tick;
        let mission = sp.mission_index < sp.mission_len;
        if mission {
            let i = sp.mission_index as usize;
            sp.target = [sp.wp_x[i], sp.wp_y[i], sp.wp_z[i]];
        }
        if !commanded && sp.velocity_until != 0 {
            // the command's time is up: brake to where the setpoint stops
            sp.target = stopping_point(here, sp.guide_v, accel);
            sp.velocity = [0.0; 3];
            sp.velocity_until = 0;
        }
        let d: [f64; 3] = std::array::from_fn(|i| sp.target[i] - here[i]);
        let dist = norm(d);
        // the velocity wanted: the command's, or towards the target, no faster than stops on it
        let want: [f64; 3] = if commanded {
            sp.velocity
        } else if dist > 0.0 {
            // (braking at half the limit: the limit leaves room to follow the profile)
            let v = sp.speed.min((accel * dist).sqrt());
            std::array::from_fn(|i| d[i] / dist * v)
        } else {
            [0.0; 3]
        };
        let dv: [f64; 3] = std::array::from_fn(|i| want[i] - sp.guide_v[i]);
        let (n, most) = (norm(dv), accel * TICK_S);
        let scale = if n > most { most / n } else { 1.0 };
        let v: [f64; 3] = std::array::from_fn(|i| sp.guide_v[i] + dv[i] * scale);
        let step: [f64; 3] = std::array::from_fn(|i| v[i] * TICK_S);
        let arrived = !commanded && (dist <= norm(step) || (dist < 1e-4 && norm(v) < 2.0 * most));
        let after = if arrived {
            sp.guide_v = [0.0; 3];
            sp.target
        } else {
            sp.guide_v = v;
            let p: [f64; 3] = std::array::from_fn(|i| here[i] + step[i]);
            // a velocity command stays inside the flight area
            std::array::from_fn(|i| p[i].clamp(k.fence_min[i], k.fence_max[i]))
        };
        if commanded {
            sp.target = after;
        }
        (sp.position, sp.height) = ([after[0], after[1]], after[2]);
        if mission && arrived {
            // there: once the estimate is too, hold, then on to the next waypoint
            let i = sp.mission_index as usize;
            let close =
                est.is_some_and(|e| norm(std::array::from_fn(|j| e[j] - sp.target[j])) <= reach);
            if sp.mission_reached == 0 && close {
                sp.mission_reached = tick.max(1);
            }
            let held = sp.mission_reached > 0
                && (tick - sp.mission_reached) as f64 * TICK_S >= sp.wp_hold[i];
            if held {
                sp.mission_index += 1;
                sp.mission_reached = 0;
                if sp.mission_index < sp.mission_len {
                    sp.yaw = sp.wp_yaw[sp.mission_index as usize];
                }
            }
        }
        (
            std::array::from_fn(|i| (after[i] - here[i]) / TICK_S),
            std::array::from_fn(|i| (sp.guide_v[i] - v_before[i]) / TICK_S),
        )
    }

    /// Whether the configured mission (mode [`mode::MISSION`]) flew its last waypoint.
    pub(super) fn mission_flown(&self) -> bool {
        self.sp.mission_len > 0 && self.sp.mission_index >= self.sp.mission_len
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use quad_config::StackConfig;

    fn att(tick: u64) -> AttitudeEst {
        AttitudeEst {
            header: Header::at(tick),
            valid: 1,
            ..Default::default()
        }
    }

    /// A height estimate at `p` (x, y, height), with fresh flow.
    fn est(tick: u64, p: [f64; 3]) -> HeightEst {
        HeightEst {
            header: Header::at(tick),
            height: p[2],
            height_valid: 1,
            position: [p[0], p[1]],
            last_flow_tick: tick,
            ..Default::default()
        }
    }

    fn cmd(id: u64, kind: u64) -> Command {
        Command {
            id,
            kind,
            ..Default::default()
        }
    }

    /// Steps `c` from tick `from` to `to` with an estimate that is where the setpoint is
    /// (a perfect vehicle); returns the last output.
    fn fly(c: &mut Controller, from: u64, to: u64) -> crate::Output {
        let mut o = crate::Output::default();
        for k in from..to {
            let sp = c.sp;
            let h = est(k, [sp.position[0], sp.position[1], sp.height]);
            o = c.step(&att(k), HEIGHT.due(k).then_some(&h), None);
        }
        o
    }

    fn commanded() -> Controller {
        let cfg = StackConfig::defaults()
            .with_overrides(&["mission.start=\"commanded\"".into()])
            .unwrap();
        Controller::new(&cfg)
    }

    #[test]
    fn the_message_and_the_configuration_hold_as_many_waypoints() {
        assert_eq!(MAX_WAYPOINTS, quad_config::MAX_MISSION_WAYPOINTS);
    }

    #[test]
    fn commands_are_refused_for_a_reason_and_each_id_applies_once() {
        let mut c = commanded();
        let mut takeoff = cmd(1, command_kind::TAKEOFF);
        takeoff.target[2] = 0.8;
        // before the calibration
        let a = c.command(&takeoff, 0).unwrap();
        assert_eq!((a.accepted, a.reason), (0, reject::NOT_CALIBRATED));
        // the same id again: already applied
        assert!(c.command(&takeoff, 1).is_none());
        fly(&mut c, 1, 10);
        assert_eq!(c.sp.phase, phase::IDLE);
        for (kind, reason) in [
            (command_kind::LAND, reject::NOT_FLYING),
            (command_kind::GOTO, reject::NOT_FLYING),
            (99, reject::UNKNOWN),
        ] {
            let a = c.command(&cmd(c.sp.last_command + 1, kind), 10).unwrap();
            assert_eq!((a.accepted, a.reason), (0, reason), "{kind}");
        }
        let mut high = cmd(10, command_kind::TAKEOFF);
        high.target[2] = 5.0;
        assert_eq!(c.command(&high, 10).unwrap().reason, reject::OUTSIDE_FENCE);
        let mut fast = cmd(11, command_kind::TAKEOFF);
        fast.target[2] = 0.8;
        fast.speed = 9.0;
        assert_eq!(c.command(&fast, 10).unwrap().reason, reject::BAD_VALUE);
        let mut poisoned = cmd(12, command_kind::GOTO);
        poisoned.target[0] = f64::NAN;
        assert_eq!(c.command(&poisoned, 10).unwrap().reason, reject::BAD_VALUE);
        // arm, disarm, take off
        assert_eq!(
            c.command(&cmd(13, command_kind::ARM), 10).unwrap().accepted,
            1
        );
        assert_eq!(c.sp.phase, phase::ARMED);
        assert_eq!(fly(&mut c, 10, 20).thrust_moments.armed, 1);
        assert_eq!(
            c.command(&cmd(14, command_kind::DISARM), 20)
                .unwrap()
                .accepted,
            1
        );
        assert_eq!(fly(&mut c, 20, 30).thrust_moments.armed, 0);
        takeoff.id = 15;
        assert_eq!(c.command(&takeoff, 30).unwrap().accepted, 1);
        assert_eq!(c.sp.phase, phase::SPIN_UP);
        fly(&mut c, 30, 3000);
        assert_eq!(c.sp.phase, phase::HOVER);
        assert!((c.sp.height - 0.8).abs() < 1e-12, "{}", c.sp.height);
        takeoff.id = 16;
        assert_eq!(c.command(&takeoff, 3000).unwrap().reason, reject::FLYING);
        let mut out = cmd(17, command_kind::GOTO);
        out.target = [3.0, 0.0, 0.8];
        assert_eq!(c.command(&out, 3000).unwrap().reason, reject::OUTSIDE_FENCE);
        // no timer lands a commanded vehicle: it holds until told
        fly(&mut c, 3000, 3000 + 40 * 500);
        assert_eq!(c.sp.phase, phase::HOVER);
        assert_eq!(
            c.command(&cmd(18, command_kind::LAND), 23000)
                .unwrap()
                .accepted,
            1
        );
        fly(&mut c, 23000, 30000);
        assert_eq!(c.sp.phase, phase::LANDED);
        assert_eq!(
            c.command(&cmd(19, command_kind::ARM), 30000)
                .unwrap()
                .reason,
            reject::DONE
        );
    }

    /// In the air from a commanded start, at tick 3000.
    fn airborne() -> Controller {
        let mut c = commanded();
        fly(&mut c, 0, 10);
        let mut t = cmd(1, command_kind::TAKEOFF);
        t.target[2] = 0.5;
        c.command(&t, 10).unwrap();
        fly(&mut c, 10, 3000);
        assert_eq!(c.sp.phase, phase::HOVER);
        c
    }

    #[test]
    fn a_goto_moves_the_setpoint_at_its_speed_and_holds_at_the_target() {
        let mut c = airborne();
        let mut g = cmd(2, command_kind::GOTO);
        g.target = [0.6, -0.8, 1.0];
        g.speed = 0.5;
        g.yaw = 0.5;
        g.yaw_set = 1;
        assert_eq!(c.command(&g, 3000).unwrap().accepted, 1);
        assert_eq!(c.sp.yaw, 0.5);
        // 1.12 m, no faster than 0.5 m/s, speeding up and slowing down at `accel` at most
        let accel = c.cfg.gains.commander.accel;
        let (mut top, mut worst_a, mut last_v) = (0.0f64, 0.0f64, [0.0; 3]);
        for k in 3000..6000 {
            let before = [c.sp.position[0], c.sp.position[1], c.sp.height];
            let o = fly(&mut c, k, k + 1);
            let after = [
                o.setpoint.position[0],
                o.setpoint.position[1],
                o.setpoint.height,
            ];
            let v: [f64; 3] = std::array::from_fn(|i| (after[i] - before[i]) / TICK_S);
            let n = |x: [f64; 3]| (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt();
            top = top.max(n(v));
            // (but the last steps onto the target, which stop from a few mm/s)
            if n(v).min(n(last_v)) > 0.01 {
                worst_a = worst_a.max(n(std::array::from_fn(|i| (v[i] - last_v[i]) / TICK_S)));
            }
            last_v = v;
        }
        assert!(top <= 0.5 + 1e-9 && top > 0.45, "{top}");
        assert!(worst_a <= accel * 1.0001, "{worst_a}");
        assert_eq!(
            [c.sp.position[0], c.sp.position[1], c.sp.height],
            [0.6, -0.8, 1.0]
        );
        // a hold brakes and stays where it stopped
        let mut g2 = cmd(3, command_kind::GOTO);
        g2.target = [-0.6, -0.8, 1.0];
        c.command(&g2, 6000).unwrap();
        fly(&mut c, 6000, 7000);
        assert!(c.sp.guide_v[0] < -0.3, "moving: {:?}", c.sp.guide_v);
        assert_eq!(
            c.command(&cmd(4, command_kind::HOLD), 7000)
                .unwrap()
                .accepted,
            1
        );
        let stopped = fly(&mut c, 7000, 9000).setpoint;
        assert_eq!(stopped.guide_v, [0.0; 3]);
        let o = fly(&mut c, 9000, 9500);
        assert_eq!(o.setpoint.position, stopped.position);
        assert!(stopped.position[0] > -0.6, "{:?}", stopped.position);
    }

    #[test]
    fn a_velocity_command_runs_for_its_time_then_holds() {
        let mut c = airborne();
        let mut v = cmd(2, command_kind::VELOCITY);
        v.velocity = [0.2, 0.0, 0.0];
        v.duration_s = 2.0;
        v.frame = frame::BODY;
        c.sp.yaw = std::f64::consts::FRAC_PI_2; // facing +y: body x is world y
        assert_eq!(c.command(&v, 3000).unwrap().accepted, 1);
        let o = fly(&mut c, 3000, 6000);
        assert!(
            o.setpoint.position[0].abs() < 1e-9,
            "{:?}",
            o.setpoint.position
        );
        // 0.2 m/s for 2 s, less what speeding up at `accel` cost, plus the braking (at half
        // of it) after: v T + v²/2a
        let a = c.cfg.gains.commander.accel;
        let want = 0.2 * 2.0 + 0.04 / (2.0 * a);
        assert!(
            (o.setpoint.position[1] - want).abs() < 2e-3,
            "{:?}",
            o.setpoint.position
        );
        assert_eq!(o.setpoint.velocity_until, 0);
        let mut too_long = cmd(3, command_kind::VELOCITY);
        too_long.velocity = [0.1, 0.0, 0.0];
        too_long.duration_s = 1000.0;
        assert_eq!(
            c.command(&too_long, 6000).unwrap().reason,
            reject::BAD_VALUE
        );
    }

    #[test]
    fn a_mission_flies_its_waypoints_holding_at_each() {
        let mut c = airborne();
        let mut m = cmd(2, command_kind::MISSION);
        m.count = 3;
        m.wp_x[..3].copy_from_slice(&[0.5, 0.5, 0.0]);
        m.wp_y[..3].copy_from_slice(&[0.0, 0.5, 0.5]);
        m.wp_z[..3].copy_from_slice(&[0.5, 0.5, 0.7]);
        m.wp_hold[..3].copy_from_slice(&[1.0, 1.0, 1.0]);
        let mut outside = m;
        outside.id = 3;
        outside.wp_x[1] = 5.0;
        assert_eq!(c.command(&m, 3000).unwrap().accepted, 1);
        assert_eq!(
            c.command(&outside, 3000).unwrap().reason,
            reject::OUTSIDE_FENCE
        );
        let mut visits = vec![];
        for k in 3000..10_000 {
            let o = fly(&mut c, k, k + 1);
            if visits.last() != Some(&o.setpoint.mission_index) {
                visits.push(o.setpoint.mission_index);
            }
        }
        assert_eq!(visits, vec![0, 1, 2, 3]);
        assert_eq!(
            [c.sp.position[0], c.sp.position[1], c.sp.height],
            [0.0, 0.5, 0.7],
            "holds at the last"
        );
        assert_eq!(c.sp.phase, phase::HOVER);
    }

    #[test]
    fn the_configured_mission_flies_its_waypoints_then_lands() {
        let cfg = StackConfig::defaults()
            .with_overrides(&[
                "mission.waypoints=[[0.3, 0.0, 0.5, 0.0, 0.5], [0.3, 0.3, 0.6, 90.0, 0.5]]".into(),
            ])
            .unwrap();
        let mut c = Controller::new(&cfg);
        let mut seen = vec![];
        for k in 0..30_000 {
            let o = fly(&mut c, k, k + 1);
            if seen.last() != Some(&o.setpoint.phase) {
                seen.push(o.setpoint.phase);
            }
            if o.setpoint.mission_index == 1 {
                assert_eq!(o.setpoint.yaw, 90f64.to_radians());
            }
        }
        assert_eq!(
            seen,
            vec![
                phase::SPIN_UP,
                phase::TAKE_OFF,
                phase::HOVER,
                phase::LAND,
                phase::LANDED
            ]
        );
    }
}
