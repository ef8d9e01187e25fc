//! The in-process rows: the plant's step, the five stages' step, and whole missions in the
//! in-process harness.

use super::table::{row, Row};
use crate::harness::{fly, RunSpec, Stack};
use anyhow::Result;
use ipc_types::*;
use plant::{Plant, PlantOptions, Rig};
use quad_config::StackConfig;
use std::time::Instant;

pub(super) fn rows(cfg: &StackConfig, quick: bool) -> Result<Vec<Row>> {
    let n = if quick { 5_000 } else { 50_000 };
    let mut rows = Vec::new();

    // plant alone, at hover, noise on
    let mut p = Plant::new(
        crate::load_profile("course")?,
        PlantOptions {
            seed: 1,
            noise: true,
            rig: Rig::Free,
        },
    );
    let om = p.hover_omega();
    p.place([0.0, 0.0, 1.0], [0.0; 3], [0.0; 3], [om; 4]);
    let pwm = [p.true_pwm_for(om); 4];
    let t0 = Instant::now();
    for i in 0..n {
        if i % 500 == 0 {
            // open loop the vehicle drifts off: put it back before it leaves the room
            p.place([0.0, 0.0, 1.0], [0.0; 3], [0.0; 3], [om; 4]);
        }
        p.step(&pwm);
    }
    assert!(!p.ended(), "the plant must be flying while measured");
    let plant_us = t0.elapsed().as_secs_f64() * 1e6 / n as f64;
    rows.push(row(
        &format!(
            "plant step ({} RK4 substeps, sensors)",
            plant::sim::SUBSTEPS
        ),
        format!("{plant_us:.2} µs/tick"),
        "noise on, at hover",
    ));

    // the five stages in-process
    let mut stack = Stack::new(cfg);
    let frame = *p.frame();
    let t0 = Instant::now();
    for k in 0..n {
        let mut f = frame;
        f.imu.header = Header::at(k as u64);
        std::hint::black_box(stack.step(&f));
    }
    let stack_us = t0.elapsed().as_secs_f64() * 1e6 / n as f64;
    rows.push(row(
        "stack step (5 stages)",
        format!("{stack_us:.2} µs/tick"),
        "sensors→mixer, one tick",
    ));

    rows.extend(missions(cfg, quick)?);
    Ok(rows)
}

/// A whole mission, both variants over the same longer one (a 35 s mission takes ~20 ms: too
/// short to time on a shared VM), best of three each.
fn missions(cfg: &StackConfig, quick: bool) -> Result<Vec<Row>> {
    let mut rows = Vec::new();
    let long_hover = if quick { 5.0 } else { 300.0 };
    let long_spec = RunSpec {
        profile: crate::load_profile("course")?,
        options: PlantOptions {
            seed: 1,
            noise: true,
            rig: Rig::Free,
        },
        config: cfg.with_overrides(&[format!("mission.hover_s={long_hover}")])?,
        max_ticks: u64::MAX,
    };
    let best_of_3 = |fly_once: &dyn Fn() -> u64| {
        let (mut ticks, mut wall) = (0u64, f64::INFINITY);
        for _ in 0..3 {
            let t0 = Instant::now();
            let n = fly_once();
            let w = t0.elapsed().as_secs_f64();
            if w < wall {
                (ticks, wall) = (n, w);
            }
        }
        (ticks, wall)
    };
    let (ticks, wall) = best_of_3(&|| fly(&long_spec, |_, _| {}).truth.len() as u64);
    rows.push(row(
        "in-process harness, before: keeping the whole trace",
        format!("{:.0}× real time", ticks as f64 * TICK_S / wall),
        &format!(
            "{:.0} ticks/s, one core (`harness::fly`, what the experiments' figures use), {:.0} s sim, best of 3",
            ticks as f64 / wall,
            ticks as f64 * TICK_S
        ),
    ));
    let (ticks, wall) = best_of_3(&|| {
        let mut n = 0u64;
        let _ = crate::harness::fly_scored(&long_spec, |_, _| n += 1);
        n
    });
    rows.push(row(
        "in-process harness",
        format!("{:.0}× real time", ticks as f64 * TICK_S / wall),
        &format!(
            "{:.0} ticks/s, one core (`harness::fly_scored`: scored as it flies, `flightctl sim`), {:.0} s sim, best of 3",
            ticks as f64 / wall,
            ticks as f64 * TICK_S
        ),
    ));
    Ok(rows)
}
