//! Our plant against its peers (tests/python/peer_plant.py): the same open-loop rotor commands
//! (hover, a collective step, roll, pitch and yaw pulses, a pitch pulse over a yaw differential,
//! a steady wind) through our plant and through rotorpy 3.0.0 and drone-models 0.1.0 configured
//! with the same numbers and effects. Where both model an effect they agree within 1e-6 of the
//! motion; where only one does, the difference is measured and printed:
//!
//! * rotorpy's rotor drag acts at each hub from the hub's own airspeed: our `aero.hub_drag`
//!   agrees with it; our drag at the centre of mass (`course`) misses the rate damping of the
//!   body's rotation;
//! * drone-models' speed-dependent lag and rotor inertia: our `motor.lag_quadratic` and
//!   `motor.rotor_inertia` agree with it, except drone-models 0.1.0's gyroscopic roll torque,
//!   −J_r·h·ω_y where the angular momentum balance gives +J_r·h·ω_y (h = Σ s_i·Ω_i): with that
//!   one sign flipped in the script it agrees with ours too.

use integration_tests::*;
use plant::{Plant, PlantOptions, Profile, Rig};
use serde_json::{json, Value};

const TICKS: usize = 500;

/// Rotor-speed commands of a scenario at tick `k`, rad/s, about the hover speed `h`.
fn command(name: &str, k: usize, h: f64) -> [f64; 4] {
    let t = k as f64 * ipc_types::TICK_S;
    let d = 20.0;
    let pulse = t < 0.1;
    match name {
        "collective" => [1.1 * h; 4],
        "roll" if pulse => [h + d, h - d, h - d, h + d],
        "pitch" if pulse => [h - d, h - d, h + d, h + d],
        "yaw" if t < 0.2 => [h + d, h - d, h + d, h - d],
        "pitch_over_yaw" => {
            let (p, y) = (if pulse { d } else { 0.0 }, 40.0);
            [h - p + y, h - p - y, h + p + y, h + p - y]
        }
        _ => [h; 4],
    }
}

fn fly(profile: &Profile, name: &str, wind: [f64; 3]) -> (Vec<Value>, Vec<[f64; 4]>) {
    let mut p = Plant::new(
        profile.clone(),
        PlantOptions {
            seed: 1,
            noise: false,
            rig: Rig::Free,
        },
    );
    let h = p.hover_omega();
    // high in a hall: no floor, wall or ground effect within the run
    p.place([0.0, 0.0, 50.0], [0.0; 3], [0.0; 3], [h; 4]);
    p.set_steady_wind(wind);
    let row = |t: &ipc_types::Truth| {
        json!({"p": t.position, "v": t.velocity, "q": t.quaternion, "w": t.body_rates,
               "rotor": t.rotor_speed})
    };
    let mut rows = vec![row(&p.frame().truth)];
    let mut cmds = Vec::new();
    for k in 0..TICKS {
        let c = command(name, k, h);
        let pwm = c.map(|w| p.true_pwm_for(w));
        // the speeds the plant commands for these PWM values (its own map, an ideal supply)
        cmds.push(pwm.map(|x| profile.omega_from_pwm(x)));
        rows.push(row(&p.step(&pwm).truth));
    }
    cmds.push(*cmds.last().unwrap());
    (rows, cmds)
}

#[test]
fn our_plant_agrees_with_rotorpy_and_drone_models() {
    let mut base = Profile::course();
    base.room.size = [200.0, 200.0, 100.0];
    let hub = {
        let mut p = base.clone();
        p.aero.hub_drag = true;
        p
    };
    // drone-models' cf2x_L250 rotor model and inertia, without drag
    let dm_tau_up = 1.0 / 7.355623702172756;
    let dm_b_down = 0.00024443862952110715 * 60.0 / std::f64::consts::TAU;
    let dm = {
        let mut p = base.clone();
        p.aero.drag = [0.0; 3];
        p.motor.tau_up = dm_tau_up;
        p.motor.tau_down = f64::INFINITY;
        p.motor.lag_quadratic = [0.0, dm_b_down];
        p.motor.rotor_inertia = 3.452e-8;
        p.check().unwrap();
        p
    };
    let mut scenarios = serde_json::Map::new();
    for name in [
        "hover",
        "collective",
        "roll",
        "pitch",
        "yaw",
        "pitch_over_yaw",
        "wind",
    ] {
        let wind = if name == "wind" {
            [1.0, 0.5, 0.0]
        } else {
            [0.0; 3]
        };
        let (h, cmd) = fly(&hub, name, wind);
        let (c, _) = fly(&base, name, wind);
        let (d, dcmd) = fly(&dm, name, wind);
        assert_eq!(cmd, dcmd, "the same commands");
        scenarios.insert(
            name.into(),
            json!({"cmd": cmd, "wind": wind, "ours": {"hub": h, "centre": c, "dm": d}}),
        );
    }
    let i = base.body.inertia;
    let input = json!({
        "vehicle": {
            "mass": base.body.mass, "inertia": [i[0][0], i[1][1], i[2][2]],
            "arm": base.body.arm_length, "yaw_torque_ratio": base.body.yaw_torque_ratio,
            "kappa": base.motor.kappa, "tau": base.motor.tau_up, "drag": base.aero.drag,
            "rotor_inertia": dm.motor.rotor_inertia, "dm_tau_up": dm_tau_up,
            "dm_b_down": dm_b_down, "tick": ipc_types::TICK_S,
        },
        "scenarios": scenarios,
    });
    let dir = scratch("peer-plant");
    let file = dir.join("in.json");
    std::fs::write(&file, input.to_string()).unwrap();
    let out = check("peer_plant.py", &[file.to_str().unwrap()]);
    let worst = |v: &Value| {
        v.as_object()
            .unwrap()
            .values()
            .map(|x| x.as_f64().unwrap())
            .fold(0.0, f64::max)
    };
    println!("scenario         rotorpy/hub  rotorpy/centre  drone-models(fixed)  drone-models");
    for (name, r) in out.as_object().unwrap() {
        println!(
            "{name:<16} {:>11.1e}  {:>14.1e}  {:>19.1e}  {:>12.1e}",
            worst(&r["rotorpy_vs_hub"]),
            worst(&r["rotorpy_vs_centre"]),
            worst(&r["dm_fixed_vs_dm"]),
            worst(&r["drone_models_vs_dm"])
        );
        // both model it: within 1e-6 of the motion
        for k in ["rotorpy_vs_hub", "dm_fixed_vs_dm"] {
            assert!(worst(&r[k]) < 1e-6, "{name} {k}: {}", r[k]);
        }
    }
    assert_eq!(out.as_object().unwrap().len(), 7, "{out}");
    // only one models it: the difference is there, and where it is expected
    let rate_gap = out["roll"]["rotorpy_vs_centre"]["w"].as_f64().unwrap();
    assert!(rate_gap > 0.05, "hub drag's rate damping: {rate_gap}");
    let gyro_gap = out["pitch_over_yaw"]["drone_models_vs_dm"]["w"]
        .as_f64()
        .unwrap();
    assert!(gyro_gap > 1e-3, "drone-models' gyroscopic sign: {gyro_gap}");
    for name in ["hover", "collective", "roll", "pitch", "yaw", "wind"] {
        // h·ω_y = 0 in these: drone-models agrees as it is
        let e = worst(&out[name]["drone_models_vs_dm"]);
        assert!(e < 1e-6, "{name}: {e}");
    }
}
