//! Beyond the write-up: a mission (config/square.toml, the example of `flightctl run --mission`)
//! flown in the harness — the commander takes off, flies to each waypoint at the mission's
//! speed, holds there once its estimate is within `commander.reach_m`, and lands after the last.
//! Figures: the true and the estimated path from above with the waypoints, and the height;
//! the table: how close the true path came to each waypoint.

use crate::flight::{End, Flight};
use crate::plot::{self, Series, Style};
use crate::report::Section;
use crate::{stack_config, world, Ctx};
use anyhow::Result;
use ipc_types::*;
use plant::{PlantOptions, Rig};
use quad_config::MissionFile;

/// How close the true path must pass a waypoint, m (the commanded-flight goal).
pub const PASS_M: f64 = 0.15;

pub fn run(ctx: &Ctx) -> Result<Section> {
    let file = ctx.config_dir.join("square.toml");
    let mission = MissionFile::load(&file, MAX_WAYPOINTS)?;
    let sets = mission.overrides();
    let cfg = stack_config(ctx)?.with_overrides(&sets)?;
    let options = PlantOptions {
        seed: ctx.seed,
        noise: true,
        rig: Rig::Free,
    };
    let (mut truth, mut est, mut height, mut height_sp) = (vec![], vec![], vec![], vec![]);
    let mut all_truth: Vec<[f64; 3]> = vec![];
    let mut reached: Vec<f64> = vec![];
    // in the hover, the true position's distance from the setpoint (where it was told to be)
    let mut off: Vec<f64> = vec![];
    let mut last_index = 0;
    let (end, t_end) = Flight::new(world(ctx)?, options, cfg, 120.0).fly(|k| {
        let p = k.frame.truth.position;
        all_truth.push(p);
        let sp = &k.out.control.setpoint;
        if sp.phase == phase::HOVER {
            let want = [sp.position[0], sp.position[1], sp.height];
            off.push((0..3).map(|i| (p[i] - want[i]).powi(2)).sum::<f64>().sqrt());
        }
        if sp.mission_index > last_index {
            reached.push(k.t);
            last_index = sp.mission_index;
        }
        if k.frame.truth.header.tick % 10 == 0 {
            truth.push((p[0], p[1]));
            if let Some(h) = k.out.height {
                est.push((h.position[0], h.position[1]));
            }
            height.push((k.t, p[2]));
            height_sp.push((k.t, sp.height));
        }
    });
    let wp: Vec<[f64; 3]> = mission
        .waypoints
        .iter()
        .map(|w| [w.x, w.y, w.height])
        .collect();
    let miss: Vec<f64> = wp
        .iter()
        .map(|w| {
            all_truth
                .iter()
                .map(|p| (0..3).map(|i| (p[i] - w[i]).powi(2)).sum::<f64>().sqrt())
                .fold(f64::INFINITY, f64::min)
        })
        .collect();
    let worst = miss.iter().cloned().fold(0.0, f64::max);
    let mut s = Section::new("mission", "A mission of waypoints (config/square.toml)");
    let places: Vec<(f64, f64)> = wp.iter().map(|w| (w[0], w[1])).collect();
    let top = ctx.out_dir.join("mission_path.png");
    plot::top_view(
        &top,
        "config/square.toml from above: true and estimated path",
        (-1.2, 1.2),
        (-1.2, 1.2),
        &[
            (
                Series {
                    label: "true path",
                    points: &truth,
                },
                Style::Lines,
            ),
            (
                Series {
                    label: "estimated path",
                    points: &est,
                },
                Style::Lines,
            ),
            (
                Series {
                    label: "waypoints",
                    points: &places,
                },
                Style::Points,
            ),
        ],
    )?;
    let hfig = ctx.out_dir.join("mission_height.png");
    plot::lines(
        &hfig,
        "config/square.toml: height",
        "t [s]",
        "height [m]",
        &[
            Series {
                label: "true",
                points: &height,
            },
            Series {
                label: "setpoint",
                points: &height_sp,
            },
        ],
    )?;
    s.figures = vec!["mission_path.png".into(), "mission_height.png".into()];
    for (i, (w, m)) in wp.iter().zip(&miss).enumerate() {
        s.row(
            &format!(
                "closest pass of waypoint {} ({:+.1}, {:+.1}, {:.1}) m",
                i + 1,
                w[0],
                w[1],
                w[2]
            ),
            "—",
            format!("{m:.3} m"),
            if *m <= PASS_M {
                "within 0.15 m"
            } else {
                "MISSED (> 0.15 m)"
            },
        );
    }
    let ended = match end {
        End::Done if last_index as usize == wp.len() => "flew every waypoint and landed",
        End::Done => "ran out of time before the last waypoint",
        End::Collision => "hit a wall",
        End::Crash => "crashed",
    };
    let worst_off = off.iter().cloned().fold(0.0, f64::max);
    s.row(
        "distance from the setpoint in the hover, RMS / largest",
        "—",
        format!("{:.3} / {worst_off:.3} m", crate::rms(&off)),
        "the true position against where the commander put the setpoint",
    );
    s.row("end", "—", format!("{ended} at {t_end:.1} s"), "");
    s.text = format!(
        "The commander flies `config/square.toml` on plant `{}` (seed {}): take-off to {:.1} m, \
         the {} waypoints at {:.2} m/s, {:.0} s at each once its estimate is within \
         `commander.reach_m` of it, then the landing. It {ended} at {t_end:.1} s; waypoints \
         reached (hold begun) at {}. {}\n",
        ctx.vehicle,
        ctx.seed,
        mission.takeoff_height.unwrap_or(0.0),
        wp.len(),
        mission.speed.unwrap_or(0.0),
        mission.waypoints[0].hold_s,
        reached
            .iter()
            .map(|t| format!("{t:.1} s"))
            .collect::<Vec<_>>()
            .join(", "),
        if worst <= PASS_M {
            format!("The true path passes within {PASS_M} m of every waypoint (the closest pass of the worst one: {worst:.3} m).")
        } else {
            format!("The true path misses a waypoint by more than {PASS_M} m (worst closest pass {worst:.3} m).")
        }
    );
    Ok(s)
}
