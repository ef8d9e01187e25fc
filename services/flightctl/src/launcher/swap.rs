//! The hot swap of a stage: a shadow instance (a new binary, or new overrides) starts beside
//! the live one, syncs to its state and steps in step with it; the live one hands over on the
//! lifecycle topic (SWAP) and exits. A shadow that dies or is not in step within
//! [`SWAP_TIMEOUT`] is stopped, and the old instance flies on.

use super::spawn::{Launch, Proc};
use anyhow::Result;
use ipc_types::*;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

pub use quad_client::swap::{SwapArgs, SwapRecord};

/// A shadow that is not in step by then is stopped; the old instance flies on.
pub const SWAP_TIMEOUT: Duration = Duration::from_secs(20);

/// FNV-1a 64 of a file, hex (identifies the binary a stage runs), cached per path and mtime.
pub fn binary_hash(path: &Path) -> String {
    use std::sync::Mutex;
    static CACHE: Mutex<Option<HashMap<(PathBuf, std::time::SystemTime), String>>> =
        Mutex::new(None);
    let mtime = std::fs::metadata(path)
        .and_then(|m| m.modified())
        .unwrap_or(std::time::UNIX_EPOCH);
    let key = (path.to_path_buf(), mtime);
    let mut cache = CACHE.lock().unwrap();
    if let Some(h) = cache.get_or_insert_with(HashMap::new).get(&key) {
        return h.clone();
    }
    let h = match std::fs::read(path) {
        Ok(bytes) => {
            let mut h: u64 = 0xcbf29ce484222325;
            for b in bytes {
                h ^= b as u64;
                h = h.wrapping_mul(0x100000001b3);
            }
            format!("{h:016x}")
        }
        Err(_) => "unreadable".repeat(2)[..16].to_string(),
    };
    cache.as_mut().unwrap().insert(key, h.clone());
    h
}

/// Whether a stage has a live instance to swap: running, not replaced, neither a shadow nor
/// handing over.
pub(super) fn is_live(procs: &[Proc], st: Stage) -> bool {
    procs.iter().any(|p| {
        p.stage() == Some(st)
            && !p.restarted
            && p.done.is_none()
            && p.shadow_for.is_none()
            && !p.swapped_out
    })
}

/// Whether a shadow is running (one swap at a time).
pub(super) fn in_progress(procs: &[Proc]) -> bool {
    procs
        .iter()
        .any(|p| p.shadow_for.is_some() && p.done.is_none())
}

/// The swaps of a run: done, failed, and the ones under way.
#[derive(Default)]
pub(super) struct Swaps {
    pub done: Vec<SwapRecord>,
    /// (stage, why) of each swap that failed.
    pub failed: Vec<(String, String)>,
    /// The arguments of each running shadow, by its instance.
    pending: HashMap<u64, SwapArgs>,
    /// A shadow's SWAP_READY text (its comparison with the old instance), by its instance.
    shadow_texts: HashMap<u64, String>,
}

impl Swaps {
    /// Starts a shadow of `st`'s live instance with the request's binary and overrides.
    pub fn start_shadow(
        &mut self,
        launch: &Launch,
        procs: &mut Vec<Proc>,
        st: Stage,
        a: SwapArgs,
    ) -> Result<()> {
        let i = procs
            .iter()
            .position(|p| {
                !p.restarted && p.done.is_none() && p.shadow_for.is_none() && p.stage() == Some(st)
            })
            .expect("checked live");
        let (_, program, mut base_args) = procs[i].stage.clone().unwrap();
        // a Python stage's first argument is its file
        let was_python = super::python::is_python(&program);
        let program = match (&a.python, &a.bin) {
            (Some(file), _) => {
                if was_python {
                    base_args.remove(0);
                }
                base_args.insert(0, file.clone());
                super::python::interpreter()?
            }
            (None, Some(bin)) => {
                if was_python {
                    base_args.remove(0);
                }
                PathBuf::from(bin)
            }
            (None, None) => program,
        };
        let mut args = base_args.clone();
        for kv in &a.sets {
            args.push("--set".into());
            args.push(kv.clone());
        }
        args.push("--shadow-of".into());
        args.push(procs[i].instance.to_string());
        let instance = 2000 + self.done.len() as u64 + procs.len() as u64;
        let mut p = launch.spawn(st.name(), &program, &args, instance)?;
        // what a later restart of the new instance starts with (no --shadow-of)
        args.truncate(args.len() - 2);
        p.stage = Some((st, program.clone(), args));
        p.shadow_for = Some(i);
        p.swap_requested = Some(Instant::now());
        tracing::info!(
            "supervisor: swapping {} (pid {}) for {} (pid {}), overrides {:?}",
            st.name(),
            procs[i].child.id(),
            program.display(),
            p.child.id(),
            a.sets
        );
        self.pending.insert(p.instance, a);
        procs.push(p);
        Ok(())
    }

    /// Takes the hand-overs announced on the lifecycle topic: a shadow's readiness (its
    /// comparison with the old instance) and the old instance's SWAP, which makes the shadow
    /// the live instance. Samples of different publishers come in no particular order:
    /// readiness is taken first, then hand-overs.
    pub fn take_handovers(
        &mut self,
        sup: &mut runtime::Runtime,
        life: &runtime::Input<StageStatus>,
        procs: &mut [Proc],
    ) -> Result<()> {
        let mut events = Vec::new();
        while let Some(m) = life.take()? {
            events.push(m);
        }
        events.sort_by_key(|m| m.event != lifecycle::SWAP_READY);
        for m in events {
            let from = m.header.instance_id;
            if m.event == lifecycle::SWAP {
                self.hand_over(sup, procs, from, m.status as u64);
            } else if m.event == lifecycle::SWAP_READY {
                self.shadow_texts.insert(from, m.text());
            }
        }
        Ok(())
    }

    /// The instance `from` handed over to its shadow at `tick`.
    fn hand_over(&mut self, sup: &mut runtime::Runtime, procs: &mut [Proc], from: u64, tick: u64) {
        let Some(old) = procs.iter().position(|p| p.instance == from) else {
            return;
        };
        let Some(new) = procs.iter().position(|p| p.shadow_for == Some(old)) else {
            return;
        };
        procs[old].swapped_out = true;
        procs[new].shadow_for = None;
        let st = procs[new].stage().unwrap();
        let took = procs[new]
            .swap_requested
            .map(|t| t.elapsed())
            .unwrap_or_default();
        let a = self
            .pending
            .remove(&procs[new].instance)
            .unwrap_or_default();
        let rec = SwapRecord {
            stage: st.name().to_string(),
            tick,
            old_pid: procs[old].child.id(),
            new_pid: procs[new].child.id(),
            binary: procs[new].program.display().to_string(),
            binary_hash: binary_hash(&procs[new].program),
            sets: a.sets.clone(),
            request_to_handover_ms: took.as_secs_f64() * 1e3,
            shadow: self
                .shadow_texts
                .remove(&procs[new].instance)
                .unwrap_or_default(),
        };
        sup.lifecycle_of(
            st,
            rec.new_pid as u64,
            lifecycle::SWAP,
            rec.tick as i64,
            &format!("tick {} hash {}", rec.tick, &rec.binary_hash[..8]),
        );
        tracing::info!(
            "supervisor: {} swapped at tick {} in {:.1} ms",
            st.name(),
            rec.tick,
            rec.request_to_handover_ms
        );
        self.done.push(rec);
    }

    /// Stops the shadows that died or never got in step: their swaps failed, and the old
    /// instances fly on.
    pub fn drop_failed_shadows(&mut self, sup: &mut runtime::Runtime, procs: &mut [Proc]) {
        for p in procs.iter_mut() {
            if p.shadow_for.is_none() {
                continue;
            }
            let timed_out = p.swap_requested.is_some_and(|t| t.elapsed() > SWAP_TIMEOUT);
            let exited = p.poll();
            if exited.is_some() || timed_out {
                p.kill();
                p.restarted = true;
                p.shadow_for = None;
                let why = match exited {
                    Some(s) => format!("shadow exited with {s}"),
                    None => format!("not in step within {SWAP_TIMEOUT:?}"),
                };
                let st = p.stage().unwrap();
                tracing::warn!("supervisor: swap of {} failed: {why}", st.name());
                sup.lifecycle_of(st, p.child.id() as u64, lifecycle::SWAP_FAILED, 0, &why);
                self.failed.push((st.name().to_string(), why));
            }
        }
    }
}
