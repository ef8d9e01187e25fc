//! The controller's loops and commander against their laws, tick by tick.

use super::*;

fn att(tick: u64, euler: [f64; 3], rates: [f64; 3]) -> AttitudeEst {
    AttitudeEst {
        header: Header::at(tick),
        euler,
        rates,
        valid: 1,
        ..Default::default()
    }
}

fn hover_ctrl() -> (Controller, StackConfig) {
    let cfg = StackConfig::defaults();
    let mut c = Controller::new(&cfg);
    let h = HeightEst {
        header: Header::at(0),
        height: 0.5,
        height_valid: 1,
        ..Default::default()
    };
    c.step(&att(0, [0.0; 3], [0.0; 3]), Some(&h), None);
    (c, cfg)
}

#[test]
fn mission_phases_follow_the_timeline() {
    let cfg = StackConfig::defaults();
    let mut c = Controller::new(&cfg);
    let mut not_valid = att(0, [0.0; 3], [0.0; 3]);
    not_valid.valid = 0;
    let o = c.step(&not_valid, None, None);
    assert_eq!(o.setpoint.phase, phase::WAIT_CAL);
    assert_eq!(
        o.thrust_moments.armed, 0,
        "no arming before the bias is valid"
    );
    let mut phases = vec![];
    for k in 1..(40 * 500) {
        let h = HeightEst {
            header: Header::at(k),
            height: 0.5,
            height_valid: 1,
            ..Default::default()
        };
        let o = c.step(
            &att(k, [0.0; 3], [0.0; 3]),
            HEIGHT.due(k).then_some(&h),
            None,
        );
        if phases.last() != Some(&o.setpoint.phase) {
            phases.push(o.setpoint.phase);
        }
    }
    assert_eq!(
        phases,
        vec![phase::SPIN_UP, phase::TAKE_OFF, phase::HOVER, phase::LAND]
    );
}

#[test]
fn altitude_law_and_tilt_compensation() {
    let (mut c, cfg) = hover_ctrl();
    // jump to hover: h_des 0.5 (the setpoint at its target), estimate 0.4 rising at 0.1 m/s,
    // level
    c.sp.phase = phase::HOVER;
    c.sp.phase_tick = 1;
    c.sp.height = 0.5;
    let h = HeightEst {
        header: Header::at(5),
        height: 0.4,
        vz: 0.1,
        height_valid: 1,
        ..Default::default()
    };
    std::sync::Arc::make_mut(&mut c.cfg).gains.hover.height_ki = 0.0;
    let o = c.step(&att(5, [0.0; 3], [0.0; 3]), Some(&h), None);
    let hv = &cfg.gains.hover;
    let az = hv.height_omega_n.powi(2) * 0.1 - 2.0 * hv.height_zeta * hv.height_omega_n * 0.1;
    let f = cfg.vehicle.mass * (cfg.vehicle.gravity + az);
    assert!((o.thrust_moments.thrust - f).abs() < 1e-12);
    // tilted 20°: thrust divided by cos φ cos θ
    let o = c.step(&att(6, [0.2, 0.1, 0.0], [0.0; 3]), None, None);
    assert!((o.thrust_moments.thrust - f / (0.2f64.cos() * 0.1f64.cos())).abs() < 1e-9);
}

#[test]
fn velocity_damping_commands_opposite_tilt() {
    let (mut c, _) = hover_ctrl();
    c.sp.phase = phase::HOVER;
    std::sync::Arc::make_mut(&mut c.cfg)
        .gains
        .hover
        .position_hold = false;
    // drifting +x and +y: pitch back (negative) and roll towards +x rotation (positive φ → −y)
    let h = HeightEst {
        header: Header::at(5),
        height: 0.5,
        v_body: [0.3, 0.2],
        height_valid: 1,
        ..Default::default()
    };
    let o = c.step(&att(5, [0.0; 3], [0.0; 3]), Some(&h), None);
    let (g, tv) = (9.81, c.cfg.gains.hover.tau_velocity);
    assert!((o.attitude_cmd.euler[1] - (-0.3 / (g * tv))).abs() < 1e-12);
    assert!((o.attitude_cmd.euler[0] - (0.2 / (g * tv))).abs() < 1e-12);
}

#[test]
fn position_integral_trims_a_steady_offset_and_resumes() {
    let (mut c, cfg) = hover_ctrl();
    c.sp.phase = phase::HOVER;
    c.sp.phase_tick = 0;
    c.sp.position = [0.0; 2];
    c.sp.height = 0.5; // at its target: the setpoint stands still
    let hv = cfg.gains.hover.clone();
    // estimated 0.2 m ahead (+x) at yaw 0: the integrator grows at e/(τv τp²) per second
    let h = |k| HeightEst {
        header: Header::at(k),
        height: 0.5,
        position: [0.2, 0.0],
        height_valid: 1,
        last_flow_tick: k,
        ..Default::default()
    };
    let mut last = Setpoint::default();
    for k in (5..5 + 500).step_by(5) {
        last = c
            .step(&att(k, [0.0; 3], [0.0; 3]), Some(&h(k)), None)
            .setpoint;
    }
    let ki = 1.0 / (hv.tau_velocity * hv.tau_position * hv.tau_position);
    let expect = ki * 0.2 * 100.0 * 5.0 * TICK_S;
    assert!(
        (last.pos_integral[0] - expect).abs() < 1e-12,
        "{:?}",
        last.pos_integral
    );
    assert_eq!(last.pos_integral[1], 0.0);
    // it adds to the proportional command: pitch back harder than P alone
    let o = c.step(&att(505, [0.0; 3], [0.0; 3]), Some(&h(505)), None);
    let p_only = -0.2 / (hv.tau_velocity * hv.tau_position) / 9.81;
    assert!(o.attitude_cmd.euler[1] < p_only - 1e-4);
    // a fresh instance resumed from the setpoint continues bit-identically
    let mut r = Controller::resume(&cfg, &o.setpoint, Some(&h(505)));
    for k in (510..600).step_by(5) {
        let a = c.step(&att(k, [0.0; 3], [0.0; 3]), Some(&h(k)), None);
        let b = r.step(&att(k, [0.0; 3], [0.0; 3]), Some(&h(k)), None);
        assert_eq!(a, b);
    }
}

#[test]
fn cascade_gives_j_alpha_plus_gyroscopic() {
    let (mut c, cfg) = hover_ctrl();
    c.sp.phase = phase::HOVER;
    let h = HeightEst {
        header: Header::at(5),
        height: 0.5,
        height_valid: 1,
        ..Default::default()
    };
    let w = [0.1, -0.2, 0.05];
    let o = c.step(&att(5, [0.05, 0.0, 0.0], w), Some(&h), None);
    let ac = cfg.attitude_gains();
    let j = cfg.vehicle.inertia;
    let rd = (o.attitude_cmd.euler[0] - 0.05) / ac.tau_angle[0];
    // the torque trim is in too (its first step sees the rate's change since hover_ctrl)
    let trim = o.setpoint.torque_trim[0];
    let alpha = (rd - w[0]) / ac.tau_rate[0] - trim;
    let cross = w[1] * j[2] * w[2] - w[2] * j[1] * w[1];
    assert!((o.thrust_moments.moments[0] - (j[0] * alpha + cross)).abs() < 1e-15);
}

#[test]
fn stale_height_is_ignored() {
    let (mut c, _) = hover_ctrl();
    c.sp.phase = phase::HOVER;
    c.sp.alt_integral = 0.0;
    std::sync::Arc::make_mut(&mut c.cfg).gains.hover.height_ki = 0.0;
    let h = HeightEst {
        header: Header::at(5),
        height: 0.2,
        height_valid: 1,
        ..Default::default()
    };
    c.step(&att(5, [0.0; 3], [0.0; 3]), Some(&h), None);
    // 200 ms later with no new estimate: no altitude correction, no tilt
    let o = c.step(&att(105, [0.0; 3], [0.0; 3]), None, None);
    assert_eq!(o.attitude_cmd.accel, [0.0; 3]);
}

/// A vertical point mass flown by the controller whose thrust is `thrust_gain` times what
/// it commands (a config κ too high by 20 % gives 1/1.2); returns the height after `secs`
/// of hover and the setpoint.
fn vertical_loop(
    cfg: &StackConfig,
    thrust_gain: f64,
    mass_gain: f64,
    secs: f64,
) -> (f64, Setpoint) {
    let mut c = Controller::new(cfg);
    let m = cfg.vehicle.mass * mass_gain;
    let (mut z, mut vz) = (0.0f64, 0.0f64);
    let mut last = Setpoint::default();
    let n = ((secs + 3.0) / TICK_S) as u64;
    for k in 0..n {
        let he = HeightEst {
            header: Header::at(k),
            height: z,
            vz,
            height_valid: (z > 0.04) as u64,
            last_flow_tick: k,
            ..Default::default()
        };
        let o = c.step(
            &att(k, [0.0; 3], [0.0; 3]),
            HEIGHT.due(k).then_some(&he),
            None,
        );
        let thrust = o.thrust_moments.thrust * thrust_gain;
        let a = thrust / m - 9.81;
        vz += a * TICK_S;
        z += vz * TICK_S;
        if z < 0.0 {
            (z, vz) = (0.0, vz.max(0.0));
        }
        last = o.setpoint;
    }
    (z, last)
}

fn long_hover() -> StackConfig {
    StackConfig::defaults()
        .with_overrides(&["mission.hover_s=100".into()])
        .unwrap()
}

#[test]
fn the_thrust_trim_absorbs_twenty_percent_of_kappa_or_mass_error() {
    let cfg = long_hover();
    for (label, tg, mg) in [
        ("kappa 20 % too high", 1.0 / 1.2, 1.0),
        ("kappa 20 % too low", 1.0 / 0.8, 1.0),
        ("mass 20 % too low", 1.0, 1.0 / 0.8),
        ("mass 20 % too high", 1.0, 1.0 / 1.2),
    ] {
        let (z, sp) = vertical_loop(&cfg, tg, mg, 20.0);
        assert!((z - 0.5).abs() < 0.01, "{label}: height {z}");
        assert_eq!(sp.phase, phase::HOVER);
        // the trim is what the error needs: g·(1/(gain) − 1)
        let need = 9.81 * (mg / tg - 1.0);
        assert!(
            (sp.alt_integral - need).abs() < 0.05,
            "{label}: trim {} vs {need}",
            sp.alt_integral
        );
    }
    // beyond the authority the trim stays within its limit, and stops growing where the
    // command is at its own (no windup past either)
    let (lo, hi) = trim_limits(&cfg);
    let (z, sp) = vertical_loop(&cfg, 0.5, 1.0, 20.0);
    assert!(
        z == 0.0 && sp.alt_integral <= hi && sp.alt_integral > 0.5 * hi,
        "{z} {}",
        sp.alt_integral
    );
    assert!(lo < 0.0 && hi <= cfg.gains.hover.trim_authority * 9.81);
}

#[test]
fn trim_limits_follow_the_configured_vehicle() {
    let cfg = StackConfig::defaults();
    let (lo, hi) = trim_limits(&cfg);
    assert!((lo + cfg.gains.hover.trim_authority * cfg.vehicle.gravity).abs() < 1e-12);
    assert_eq!(hi, -lo, "the course vehicle has headroom to spare");
    // a vehicle with little headroom: the upper limit is half of it
    let weak = cfg
        .with_overrides(&["vehicle.kappa=2.0e-8".into()])
        .unwrap();
    let (_, hi) = trim_limits(&weak);
    let v = &weak.vehicle;
    let om = (255.0 - v.pwm_offset) / v.pwm_slope;
    let headroom = 4.0 * 2.0e-8 * om * om * v.factor_at(om) / v.mass - v.gravity;
    assert!(0.5 * headroom < weak.gains.hover.trim_authority * v.gravity);
    assert!((hi - 0.5 * headroom).abs() < 1e-9, "{hi} vs {headroom}");
}

#[test]
fn the_torque_trim_cancels_a_steady_torque() {
    // roll axis alone: J·ω' = M + d with a centre-of-mass torque d, the moment reaching the
    // body through the motors' lag
    let cfg = long_hover();
    let j = cfg.vehicle.inertia[0];
    let d = 0.002 * cfg.vehicle.mass * cfg.vehicle.gravity; // a 2 mm offset
    let run = |cfg: &StackConfig| {
        let mut c = Controller::new(cfg);
        c.sp.phase = phase::HOVER;
        c.sp.phase_tick = 0;
        let (mut th, mut w, mut applied) = (0.0f64, 0.0f64, 0.0f64);
        let lag = 1.0 - (-TICK_S / cfg.vehicle.motor_tau_up).exp();
        for k in 0..(10.0 / TICK_S) as u64 {
            let he = HeightEst {
                header: Header::at(k),
                height: 0.5,
                height_valid: 1,
                last_flow_tick: k,
                ..Default::default()
            };
            let o = c.step(
                &att(k, [th, 0.0, 0.0], [w, 0.0, 0.0]),
                HEIGHT.due(k).then_some(&he),
                None,
            );
            applied += lag * (o.thrust_moments.moments[0] - applied);
            w += (applied + d) / j * TICK_S;
            th += w * TICK_S;
        }
        (th, c.sp.torque_trim[0])
    };
    let (th, i) = run(&cfg);
    assert!(th.abs() < 1e-4, "angle error with the trim: {th}");
    assert!(
        (i * j - d).abs() < 1e-7,
        "the trim is the torque: {}",
        i * j
    );
    // without it the P cascade leaves e = d·τa·τr/J
    let p_only = cfg
        .with_overrides(&["attitude_control.torque_trim_s=[0.0, 0.0, 0.0]".into()])
        .unwrap();
    let (th, _) = run(&p_only);
    let ac = &cfg.gains.attitude_control;
    let want = d * ac.tau_angle[0] * ac.tau_rate[0] / j;
    assert!((th / want - 1.0).abs() < 0.02, "{th} vs {want}");
}

fn hover_at(c: &mut Controller, k: u64, flow_tick: u64, battery: Option<f64>) -> Output {
    let he = HeightEst {
        header: Header::at(k),
        height: 0.5,
        height_valid: 1,
        last_flow_tick: flow_tick,
        v_body: [0.3, 0.0],
        ..Default::default()
    };
    let b = battery.map(|v| Battery {
        header: Header::at(k),
        voltage_v: v,
        status: battery_status::VALID,
    });
    c.step(
        &att(k, [0.0; 3], [0.0; 3]),
        HEIGHT.due(k).then_some(&he),
        b.as_ref().filter(|_| BATTERY.due(k)),
    )
}

#[test]
fn a_low_battery_lands_after_its_delay_and_says_why() {
    let cfg = long_hover();
    let mut c = Controller::new(&cfg);
    c.sp.phase = phase::HOVER;
    let bg = cfg.gains.battery.clone();
    let mut k = 5;
    // a healthy battery: nothing happens
    while k < 1000 {
        let o = hover_at(&mut c, k, k, Some(3.9));
        assert_eq!(o.setpoint.phase, phase::HOVER);
        k += 1;
    }
    // the voltage drops below the threshold: the filter follows, then the delay runs
    let mut landed_at = None;
    while k < 4000 {
        let o = hover_at(&mut c, k, k, Some(3.0));
        if o.setpoint.phase == phase::LAND {
            assert_eq!(o.setpoint.land_reason, land_reason::LOW_BATTERY);
            landed_at = Some(k);
            break;
        }
        k += 1;
    }
    let below = o_low_tick(&mut Controller::new(&cfg), bg.filter);
    let at = landed_at.expect("lands");
    let t = (at - 1000) as f64 * TICK_S;
    assert!(
        t >= bg.land_after_s && t < bg.land_after_s + below + 0.05,
        "{t} s"
    );
    // a dip shorter than the delay does not land
    let mut c = Controller::new(&cfg);
    c.sp.phase = phase::HOVER;
    for k in 5..3000u64 {
        let v = if (1000..1100).contains(&k) { 2.5 } else { 3.9 };
        assert_eq!(
            hover_at(&mut c, k, k, Some(v)).setpoint.phase,
            phase::HOVER,
            "{k}"
        );
    }
}

/// Seconds the filtered voltage takes from 3.9 V to below the threshold on 3.0 V samples.
fn o_low_tick(c: &mut Controller, filter: f64) -> f64 {
    let land = c.cfg.gains.battery.land_v;
    let (mut v, mut n) = (3.9f64, 0);
    while v >= land {
        v += filter * (3.0 - v);
        n += 1;
    }
    n as f64 * BATTERY.divider as f64 * TICK_S
}

#[test]
fn lost_flow_holds_the_trimmed_level_then_lands() {
    let cfg = long_hover();
    let hv = cfg.gains.hover.clone();
    let mut c = Controller::new(&cfg);
    c.sp.phase = phase::HOVER;
    c.sp.pos_integral = [0.1, -0.05];
    // fresh flow reporting 0.3 m/s forward: the damping pitches back
    let o = hover_at(&mut c, 5, 5, None);
    assert!(
        o.attitude_cmd.euler[1] < -0.02,
        "{:?}",
        o.attitude_cmd.euler
    );
    // flow last seen at tick 5: after flow_hold_s the command is the trim alone
    let k = 5 + (hv.flow_hold_s / TICK_S) as u64 + 10;
    let o = hover_at(&mut c, k, 5, None);
    let g = cfg.vehicle.gravity;
    assert!((o.attitude_cmd.euler[1] - (-c.sp.pos_integral[0] / g)).abs() < 1e-12);
    assert!((o.attitude_cmd.euler[0] - (c.sp.pos_integral[1] / g)).abs() < 1e-12);
    assert_eq!(o.setpoint.phase, phase::HOVER);
    // lost for flow_land_s: land, and say why
    let mut k = k;
    let landed = loop {
        k += 1;
        let o = hover_at(&mut c, k, 5, None);
        if o.setpoint.phase == phase::LAND {
            break k;
        }
    };
    assert_eq!(c.sp.land_reason, land_reason::FLOW_LOST);
    assert!(((landed - 5) as f64 * TICK_S - hv.flow_land_s).abs() < 0.011);
}

#[test]
fn the_cascade_margins_are_those_of_the_loops_in_closed_form() {
    // no lag, no delay: L_r = 1/(τ_r s) has 90°; L_a = 1/(τ_a s (τ_r s + 1)) crosses where
    // ω² τ_a² (1 + ω² τ_r²) = 1 and has 90° − atan(ω τ_r) there
    let (tr, ta) = (0.035, 0.097);
    let (r, a) = quad_config::cascade_margins(tr, ta, 0.0, 0.0);
    let x = (-1.0 + (1.0 + 4.0 * (tr / ta).powi(2)).sqrt()) / (2.0 * tr * tr);
    let w = x.sqrt();
    assert!((r - 90.0).abs() < 1e-9, "{r}");
    assert!(
        (a - (90.0 - (w * tr).atan().to_degrees())).abs() < 1e-9,
        "{a}"
    );
    // a delay only takes phase: ω_c d off the rate loop's margin at its crossover 1/τ_r
    let (r, _) = quad_config::cascade_margins(tr, ta, 0.0, 0.004);
    assert!((r - (90.0 - (0.004 / tr).to_degrees())).abs() < 1e-9, "{r}");
}

#[test]
fn slower_motors_slow_the_attitude_loops_only_below_the_phase_margin() {
    // the motors' own lag (no compensation in the mixer)
    let cfg = StackConfig::defaults()
        .with_overrides(&["gains.mixer.lag_target_s=0.0".into()])
        .unwrap();
    let ac = &cfg.gains.attitude_control;
    // the course vehicle (30 ms) and `mismatch` (50/60 ms) fly the tuned time constants
    assert_eq!(cfg.attitude_gains().tau_rate, ac.tau_rate);
    let lag = |up: f64, down: f64| {
        cfg.with_overrides(&[
            format!("vehicle.motor_tau_up={up}"),
            format!("vehicle.motor_tau_down={down}"),
        ])
        .unwrap()
        .attitude_gains()
    };
    assert_eq!(lag(0.05, 0.06).tau_rate, ac.tau_rate);
    // 140 ms motors: the cascade slows, rate loop, angle loop and trim by one factor, until
    // its weaker loop keeps the margin
    let g = lag(0.14, 0.14);
    assert!(g.scale > 1.5, "{g:?}");
    assert!((g.tau_angle[0] / g.tau_rate[0] - ac.tau_angle[0] / ac.tau_rate[0]).abs() < 1e-12);
    assert!((g.torque_trim_s[1] - ac.torque_trim_s[1] * g.scale).abs() < 1e-12);
    let (_, a) = quad_config::cascade_margins(g.tau_rate[0], g.tau_angle[0], 0.14, ac.loop_delay_s);
    assert!(
        a >= ac.phase_margin_deg && a < ac.phase_margin_deg + 1e-6,
        "{a}"
    );
    // a little faster and it would not
    let (_, a) = quad_config::cascade_margins(
        0.999 * g.tau_rate[0],
        0.999 * g.tau_angle[0],
        0.14,
        ac.loop_delay_s,
    );
    assert!(a < ac.phase_margin_deg, "{a}");
    // a margin of 0 flies the configured constants whatever the motors
    let plain = cfg
        .with_overrides(&[
            "vehicle.motor_tau_up=0.14".into(),
            "vehicle.motor_tau_down=0.14".into(),
            "gains.attitude_control.phase_margin_deg=0.0".into(),
        ])
        .unwrap()
        .attitude_gains();
    assert_eq!(plain.tau_rate, ac.tau_rate);
    // the mixer's lag compensation: 140 ms motors answer as the target's, and fly the tuned
    // time constants
    let led = StackConfig::defaults()
        .with_overrides(&[
            "vehicle.motor_tau_up=0.14".into(),
            "vehicle.motor_tau_down=0.14".into(),
        ])
        .unwrap();
    let g = led.attitude_gains();
    assert_eq!(g.motor_tau, led.gains.mixer.lag_target_s);
    assert_eq!(g.tau_rate, led.gains.attitude_control.tau_rate);
}

#[test]
fn a_commanded_manoeuvre_does_not_wind_the_torque_trim_up() {
    // the roll axis of a vehicle as configured (the moment through the motor lag), no
    // disturbance: a 30° roll step leaves the trim near zero
    let cfg = long_hover();
    let j = cfg.vehicle.inertia[0];
    let mut c = Controller::new(&cfg);
    c.sp.phase = phase::HOVER;
    c.sp.override_att = 0;
    // (the moment reaches the body with the lag the controller flies on: the mixer's)
    let lag = 1.0 - (-TICK_S / c.attitude_gains().motor_tau).exp();
    let (mut th, mut w, mut applied) = (0.0f64, 0.0f64, 0.0f64);
    let mut worst = 0.0f64;
    for k in 0..(3.0 / TICK_S) as u64 {
        let he = HeightEst {
            header: Header::at(k),
            height: 0.5,
            height_valid: 1,
            last_flow_tick: k,
            ..Default::default()
        };
        if k == 500 {
            std::sync::Arc::make_mut(&mut c.cfg)
                .gains
                .mission
                .attitude_steps = vec![];
        }
        let mut a = att(k, [th, 0.0, 0.0], [w, 0.0, 0.0]);
        a.euler[0] = th - if k >= 500 { 30f64.to_radians() } else { 0.0 };
        let o = c.step(&a, HEIGHT.due(k).then_some(&he), None);
        applied += lag * (o.thrust_moments.moments[0] - applied);
        w += applied / j * TICK_S;
        th += w * TICK_S;
        worst = worst.max(o.setpoint.torque_trim[0].abs());
    }
    // a 30° step needs angular accelerations of hundreds of rad/s²; the trim stays a few
    let peak_alpha = 30f64.to_radians()
        / (cfg.gains.attitude_control.tau_angle[0] * cfg.gains.attitude_control.tau_rate[0]);
    assert!(worst < 0.02 * peak_alpha, "trim {worst} vs α {peak_alpha}");
}
