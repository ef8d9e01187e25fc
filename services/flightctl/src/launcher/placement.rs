//! Where the pipeline's processes run: the default CPU split of a recording lockstep pipeline,
//! the CPU its stages share, and pinning threads.

use super::PipelineSpec;
use ipc_types::Stage;
use runtime::Clock;

/// The CPU the plant and stages of a lockstep pipeline share with doorbells (`split`, or
/// `QUAD_PIN_STAGES` set by the user), if they share one.
pub(super) fn shared_stage_cpu(
    spec: &PipelineSpec,
    split: Option<(usize, usize)>,
) -> Option<usize> {
    if spec.clock != Clock::Lockstep || !runtime::bells_enabled() {
        return None;
    }
    let pinned = std::env::var("QUAD_PIN_STAGES")
        .ok()
        .and_then(|v| v.parse::<usize>().ok());
    split.map(|(stages, _)| stages).or(pinned)
}

/// The CPUs this process may run on, as it started (before any pinning).
fn allowed_cpus() -> &'static [usize] {
    static CPUS: std::sync::OnceLock<Vec<usize>> = std::sync::OnceLock::new();
    CPUS.get_or_init(runtime::allowed_cpus)
}

/// Default placement of a recording lockstep pipeline: plant and stages on one CPU, monitor and
/// recorder on another (`QUAD_PIN_STAGES` / `QUAD_PIN_OBSERVERS` in the children's environment).
/// The lockstep stages hand each tick on in sequence, so one CPU serves them (they spin-yield to
/// each other) while the recorder, which needs about half a core, works on the other instead of
/// competing with spinning stages (`flightctl bench`: "lockstep full stack, recorder on" against
/// "…, before: not split over the CPUs"). Without the recorder the stages are faster spread
/// over both CPUs (−20 % pinned), so only a recording pipeline is split. The pair is chosen by
/// the pipeline's name, so that parallel pipelines (tests) spread over the CPUs. Not used in
/// real time, with `--pin-cpu`, when either variable is already set, with fewer than 2 CPUs, or
/// with `QUAD_PIN=off`.
pub(super) fn default_split(opts: &PipelineSpec) -> Option<(usize, usize)> {
    let recording = opts.stages.iter().any(|(st, _, _)| *st == Stage::Recorder);
    if opts.clock != Clock::Lockstep || opts.pin_cpu.is_some() || !recording {
        return None;
    }
    let set = |k: &str| std::env::var_os(k).is_some();
    if set("QUAD_PIN_STAGES")
        || set("QUAD_PIN_OBSERVERS")
        || std::env::var("QUAD_PIN").is_ok_and(|v| v == "off")
    {
        return None;
    }
    let cpus = allowed_cpus();
    if cpus.len() < 2 {
        return None;
    }
    // FNV-1a of the name
    let h = opts
        .pipeline
        .bytes()
        .fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
            (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
        });
    let a = (h % cpus.len() as u64) as usize;
    Some((cpus[a], cpus[(a + 1) % cpus.len()]))
}

/// Restores the calling thread's CPU affinity when dropped.
pub(super) struct AffinityGuard(Option<libc::cpu_set_t>);

impl AffinityGuard {
    pub fn save() -> AffinityGuard {
        unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            let ok =
                libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) == 0;
            AffinityGuard(ok.then_some(set))
        }
    }
}

impl Drop for AffinityGuard {
    fn drop(&mut self) {
        if let Some(set) = &self.0 {
            unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), set) };
        }
    }
}

/// Pins the calling thread (and what it forks) to one CPU.
pub fn pin_to(cpu: usize) {
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut set);
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
    }
}
