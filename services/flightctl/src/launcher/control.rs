//! Serving the control requests of `flightctl status / restart / stop / swap`: each is answered
//! at once (status in full; the others accepted or refused with the reason), and what was
//! accepted is handed to the watch loop to carry out.

use super::restart::RestartEvent;
use super::spawn::Proc;
use super::swap::{self, binary_hash, SwapArgs, SwapRecord};
use super::PipelineSpec;
use crate::monitor;
use anyhow::Result;
use ipc_types::*;
use quad_config::StackConfig;
use std::path::Path;
use std::sync::Mutex;

/// What the requests of one round asked the supervisor to do.
#[derive(Default)]
pub(super) struct Requested {
    pub stop: bool,
    pub restart: Option<Stage>,
    pub swap: Option<(Stage, SwapArgs)>,
}

/// Answers every waiting request.
pub(super) fn serve(
    server: &runtime::control::ControlServer,
    spec: &PipelineSpec,
    procs: &[Proc],
    latest: &Mutex<monitor::Latest>,
    restarts: &[RestartEvent],
    swaps: &[SwapRecord],
    commands: &mut super::commands::Commands,
) -> Result<Requested> {
    let mut asked = Requested::default();
    server.serve(|req| match req.command {
        control::COMMAND => commands.answer(req, latest.lock().unwrap().truth_tick),
        control::STATUS => ControlResponse::new(
            true,
            &status_json(procs, &latest.lock().unwrap(), restarts, swaps),
        ),
        control::SWAP => {
            let (resp, swap) = answer_swap(req, spec, procs);
            if swap.is_some() {
                asked.swap = swap;
            }
            resp
        }
        control::STOP => {
            asked.stop = true;
            ControlResponse::new(true, "stopping")
        }
        control::RESTART => match Stage::ALL.get(req.stage as usize) {
            Some(st)
                if procs
                    .iter()
                    .any(|p| p.stage() == Some(*st) && !p.restarted && p.done.is_none()) =>
            {
                asked.restart = Some(*st);
                ControlResponse::new(true, &format!("restarting {}", st.name()))
            }
            _ => ControlResponse::new(false, "no such running stage"),
        },
        _ => ControlResponse::new(false, "unknown command"),
    })?;
    Ok(asked)
}

/// A swap request: accepted (with the stage and its arguments) when the stage is one of the
/// stack's and live, no other swap runs, the binary exists and the overrides load.
fn answer_swap(
    req: &ControlRequest,
    spec: &PipelineSpec,
    procs: &[Proc],
) -> (ControlResponse, Option<(Stage, SwapArgs)>) {
    let refuse = |why: &str| (ControlResponse::new(false, why), None);
    match (
        Stage::ALL.get(req.stage as usize).copied(),
        serde_json::from_str::<SwapArgs>(&req.text()),
    ) {
        (_, Err(e)) => refuse(&format!("bad swap arguments: {e}")),
        (Some(st), Ok(_)) if stack_stage(st).is_none() => refuse(&format!(
            "{} cannot be swapped (stages: {})",
            st.name(),
            stack_names()
        )),
        (Some(_), Ok(_)) if swap::in_progress(procs) => refuse("another swap is in progress"),
        (Some(st), Ok(a)) if swap::is_live(procs, st) => {
            if let Some(b) = &a.bin {
                if !Path::new(b).is_file() {
                    return refuse(&format!("no binary at {b}"));
                }
            }
            if let Some(f) = &a.python {
                if !Path::new(f).is_file() {
                    return refuse(&format!("no Python stage at {f}"));
                }
                if let Err(e) = super::python::interpreter() {
                    return refuse(&format!("{e:#}"));
                }
            }
            if let Err(e) =
                StackConfig::load_dir(&spec.config_dir).and_then(|c| c.with_overrides(&a.sets))
            {
                return refuse(&format!("{e:#}"));
            }
            (
                ControlResponse::new(true, &format!("swapping {}", st.name())),
                Some((st, a)),
            )
        }
        _ => refuse("no such running stage"),
    }
}

/// `flightctl status --json`: one entry per running process.
fn status_json(
    procs: &[Proc],
    l: &monitor::Latest,
    restarts: &[RestartEvent],
    swaps: &[SwapRecord],
) -> String {
    let mut rows = Vec::new();
    for p in procs
        .iter()
        .filter(|p| !(p.restarted || (p.swapped_out && p.done.is_some())))
    {
        let stage = Stage::from_name(&p.name);
        let beat = stage.and_then(|s| l.status.get(&(s as u64)));
        rows.push(serde_json::json!({
            "stage": p.name,
            "pid": p.child.id(),
            "instance": p.instance,
            // (a Python stage: the interpreter and its file)
            "binary": match &p.stage {
                Some((_, prog, args)) if super::python::is_python(prog) => {
                    format!("{} {}", prog.display(), args.first().map_or("", String::as_str))
                }
                _ => p.program.display().to_string(),
            },
            "last_tick": beat.map(|b| b.header.tick),
            "binary_hash": binary_hash(&p.program),
            "health": match (p.done, p.shadow_for.is_some(), p.swapped_out) {
                (Some(s), _, _) => format!("exited ({s})"),
                (None, true, _) => "shadow".to_string(),
                (None, _, true) => "handing over".to_string(),
                (None, false, false) => "running".to_string(),
            },
            "restarts": restarts.iter().filter(|r| Some(r.stage) == stage).count(),
        }));
    }
    serde_json::json!({ "tick": l.truth_tick, "processes": rows, "swaps": swaps, "restarts": restarts.iter().map(|r| serde_json::json!({"stage": r.stage.name(), "tick": r.tick, "reason": r.reason, "pid": r.pid})).collect::<Vec<_>>() }).to_string()
}
