//! Where and how a process runs: its CPU (`QUAD_PIN_STAGES`, `QUAD_PIN_OBSERVERS`, the control
//! chain dealt over the CPUs), its scheduling class (SCHED_BATCH on the stages' shared CPU,
//! SCHED_FIFO in real time for the plant, the stages and the monitor, taken when the loop
//! starts and given up when it ends), the CPU wake-up latency it asks of the kernel, and what
//! the kernel gave a thread. Every `sched_*` and affinity call of the runtime is here.

use crate::observer::is_observer;
use crate::runtime::Runtime;
use crate::settings;
use crate::Clock;
use anyhow::Result;
use ipc_types::Stage;

/// Whether the plant and stages are pinned to one CPU (`QUAD_PIN_STAGES`).
pub(crate) fn stages_share_a_cpu() -> bool {
    settings::pin_cpu(false).is_some_and(|c| c >= 0)
}

/// Placement of the calling thread, from the environment (all optional), when the process
/// starts: `QUAD_PIN_STAGES=CPU` / `QUAD_PIN_OBSERVERS=CPU` pin the plant and stages / the
/// monitor and recorder to one CPU; lockstep stages with doorbells that share a CPU run under
/// SCHED_BATCH. Real-time priority comes later, in [`go_realtime`].
pub(crate) fn tune_thread(stage: Stage, clock: Clock, doorbells: bool) {
    let observer = is_observer(stage);
    if let Some(cpu) = pinned_cpu(stage).filter(|c| (0..1024).contains(c)) {
        if !set_affinity(&[cpu as usize]) {
            tracing::warn!("{}: cannot pin to CPU {cpu}", stage.name());
        }
    }
    if clock == Clock::Lockstep && !observer && stages_share_a_cpu() && doorbells {
        // a woken SCHED_BATCH task does not preempt the one that woke it: the producer
        // finishes its turn and sleeps, then the consumer runs (one switch per hop, not two)
        let param = libc::sched_param { sched_priority: 0 };
        if unsafe { libc::sched_setscheduler(0, libc::SCHED_BATCH, &param) } != 0 {
            tracing::debug!("{}: cannot set SCHED_BATCH", stage.name());
        }
    }
    if clock == Clock::Realtime {
        // absolute sleeps (pacing, anticipation) wake on time, not up to 50 µs late
        unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong) };
    }
}

/// `QUAD_PIN_STAGES` / `QUAD_PIN_OBSERVERS`: the CPU the user placed this process on (any
/// number: one out of range pins nothing, and still keeps the chain's placement off).
fn pinned_cpu(stage: Stage) -> Option<i32> {
    settings::pin_cpu(is_observer(stage))
}

/// Real-time priority of the calling thread, taken when its loop starts rather than when the
/// process does (a stage started in flight, a hot swap's shadow or a restart, that opened its
/// topics under SCHED_FIFO on a chain CPU would hold that CPU from the chain for 4–6 ticks;
/// RELIABILITY.md): in real time the plant and stages run under SCHED_FIFO at
/// `QUAD_RT_PRIORITY` (default 5; the tuned profile 10) and the monitor one below it
/// ([`rt_priority_of`]), when the system allows it (root, CAP_SYS_NICE or RLIMIT_RTPRIO; the
/// kernel's RT throttling still applies). The stages sleep on their inputs there: nothing spins
/// under that priority but the tuned profile's anticipation. Then `QUAD_RT_PIN=chain`
/// ([`rt_pin_chain`]) deals the plant and stages over the CPUs unless `QUAD_PIN_STAGES` placed
/// them (`QUAD_PIN=off`, the launcher's lockstep split, does not turn it off).
/// Whether SCHED_FIFO was taken.
fn go_realtime(stage: Stage, clock: Clock) -> bool {
    if clock != Clock::Realtime {
        return false;
    }
    let Some(prio) = rt_priority_of(stage) else {
        return false;
    };
    if !set_rt_priority(stage, prio) {
        return false;
    }
    if is_observer(stage) || pinned_cpu(stage).is_some() {
        return true;
    }
    let chain = rt_pin_chain()
        .map_err(|e| tracing::warn!("{}: {e:#}: not pinned", stage.name()))
        .unwrap_or(false);
    if let Some(cpu) = chain.then(|| chain_cpu(stage, &allowed_cpus())).flatten() {
        if !set_affinity(&[cpu as usize]) {
            tracing::warn!("{}: cannot pin to CPU {cpu}", stage.name());
        }
    }
    true
}

/// The SCHED_FIFO priority `stage` takes in real time: `QUAD_RT_PRIORITY` for the plant and
/// stages, one below it (at least 1) for the monitor, which reads every sample of the run and
/// must not be starved by the machine's other work, nor delay the chain; none for the other
/// observers (the recorder yields under SCHED_IDLE while it keeps up, the bridge and the
/// supervisor are not on the control path) and none with `QUAD_RT_PRIORITY=0`.
pub fn rt_priority_of(stage: Stage) -> Option<i32> {
    let prio = settings::rt_priority()?;
    match stage {
        Stage::Monitor => Some((prio - 1).max(1)),
        s if is_observer(s) => None,
        _ => Some(prio),
    }
}

/// Whether this process may take SCHED_FIFO at `prio` (tried on a thread of its own, which ends
/// with it): the error the kernel gives when not (EPERM: neither root, CAP_SYS_NICE nor an
/// RLIMIT_RTPRIO of `prio`). The launcher asks once for the whole pipeline, whose processes
/// inherit its credentials and limits, and says what it means.
pub fn may_take_rt_priority(prio: i32) -> std::io::Result<()> {
    std::thread::spawn(move || {
        let param = libc::sched_param {
            sched_priority: prio,
        };
        if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0 {
            Ok(())
        } else {
            Err(std::io::Error::last_os_error())
        }
    })
    .join()
    .unwrap_or_else(|_| Err(std::io::Error::other("the probe thread panicked")))
}

/// The scheduling policy and priority of thread (or process) `tid`, as the kernel has them
/// now; `None` when it is gone.
pub fn scheduling_of(tid: i32) -> Option<(i32, i32)> {
    let policy = unsafe { libc::sched_getscheduler(tid) };
    let mut param = libc::sched_param { sched_priority: 0 };
    if policy < 0 || unsafe { libc::sched_getparam(tid, &mut param) } != 0 {
        return None;
    }
    Some((policy & !libc::SCHED_RESET_ON_FORK, param.sched_priority))
}

/// The name of a scheduling policy (`SCHED_FIFO`, …).
pub fn policy_name(policy: i32) -> &'static str {
    match policy {
        libc::SCHED_OTHER => "SCHED_OTHER",
        libc::SCHED_FIFO => "SCHED_FIFO",
        libc::SCHED_RR => "SCHED_RR",
        libc::SCHED_BATCH => "SCHED_BATCH",
        libc::SCHED_IDLE => "SCHED_IDLE",
        6 => "SCHED_DEADLINE",
        _ => "unknown",
    }
}

/// The calling thread's id (what [`scheduling_of`] takes).
pub fn thread_id() -> i32 {
    unsafe { libc::gettid() }
}

/// Back to the normal scheduler once the loop is over, before the process closes its ports
/// (an instance retiring in flight, a hot swap's old one, that tore its node down under
/// SCHED_FIFO on a chain CPU would cost the chain a tick; RELIABILITY.md).
fn leave_realtime(stage: Stage) {
    let param = libc::sched_param { sched_priority: 0 };
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) } != 0 {
        tracing::debug!(
            "{}: cannot leave SCHED_FIFO: {}",
            stage.name(),
            std::io::Error::last_os_error()
        );
    }
}

/// Restricts the calling thread to `cpus`; whether the kernel took it.
fn set_affinity(cpus: &[usize]) -> bool {
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for c in cpus.iter().filter(|c| **c < libc::CPU_SETSIZE as usize) {
            libc::CPU_SET(*c, &mut set);
        }
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) == 0
    }
}

/// SCHED_FIFO at priority `prio` for the calling thread; whether it was set. Not allowed (no
/// CAP_SYS_NICE, RLIMIT_RTPRIO below `prio`): a debug line only, since the launcher says it once
/// for the pipeline ([`may_take_rt_priority`]) and the summary records what each process got.
fn set_rt_priority(stage: Stage, prio: i32) -> bool {
    let param = libc::sched_param {
        sched_priority: prio,
    };
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
        tracing::debug!(
            "{}: cannot set SCHED_FIFO priority {prio}: {}",
            stage.name(),
            std::io::Error::last_os_error()
        );
        return false;
    }
    true
}

/// `QUAD_RT_PIN=chain` (the tuned real-time profile, [`crate::RT_TUNED`]): each process of the
/// control chain pins itself to a CPU by its place in the chain ([`chain_cpu`]). With every stage
/// polling for its input (anticipation), the processes that share a CPU take turns at each
/// `sched_yield`, and a stage whose input has come waits for the others' turns; with the chain
/// laid over the CPUs in turn, most hops go to a process polling on the other CPU. Real-time
/// sensor→actuator p50 / p99 66–72 / 126–164 µs left to the kernel's placement, 45–62 / 86–119
/// µs so (AMD EPYC, 2 vCPUs, 3 + 3 interleaved runs). Not in the default profile:
/// there the stages sleep, and a wake-up goes faster to whichever CPU is idle (p50 130–137 µs
/// free, 151–177 pinned). Only under SCHED_FIFO (`QUAD_RT_PRIORITY`, which needs root): the
/// gain was measured there, where a polling stage's turn ends only at its `sched_yield`. Any
/// other value than `chain` or `off` is an error (the launcher and [`Runtime::new`] refuse it
/// before anything starts).
pub fn rt_pin_chain() -> Result<bool> {
    settings::rt_pin_chain()
}

/// The CPU of a control-chain process in `cpus` (the CPUs it may run on): the chain's order
/// (plant, sensors, attitude, heightflow, controller, mixer: `Stage`'s numbering) dealt over
/// them in turn, so that on 2 CPUs each stage's consumer is on the other CPU (one hop of the
/// chain's five in a tick without heights, attitude → controller, stays). None for an
/// observer, or with fewer than 2 CPUs.
pub fn chain_cpu(stage: Stage, cpus: &[usize]) -> Option<i32> {
    if is_observer(stage) || cpus.len() < 2 {
        return None;
    }
    Some(cpus[stage as usize % cpus.len()] as i32)
}

/// The CPUs this process may run on (its affinity mask).
pub fn allowed_cpus() -> Vec<usize> {
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            return vec![];
        }
        (0..libc::CPU_SETSIZE as usize)
            .filter(|c| libc::CPU_ISSET(*c, &set))
            .collect()
    }
}

/// A PM QoS request for a CPU wake-up latency (`/dev/cpu_dma_latency`), held while the value
/// lives; the kernel drops it when the file closes (also when the process dies).
/// `QUAD_RT_CPU_LATENCY_US=0` keeps idle CPUs polling instead of halting: on the reference VM
/// (cpuidle driver `haltpoll`) a halted vCPU takes ~20 µs to wake, which every iceoryx2 event
/// and every timed sleep pays — raw event ping-pong p50 23.8 → 4.8 µs, timed-sleep overshoot
/// p50 51 → 28 µs. It costs power (idle CPUs spin), so it is opt-in, for real time only, and
/// needs write access to the device (root); without it a warning says so and the run goes on.
pub struct CpuLatencyRequest {
    _file: std::fs::File,
    pub us: i32,
}

impl CpuLatencyRequest {
    pub const DEVICE: &'static str = "/dev/cpu_dma_latency";

    /// The request asked for by `QUAD_RT_CPU_LATENCY_US` in real time (`None` otherwise, or when
    /// the device cannot be written: logged).
    pub fn from_env(clock: Clock) -> Option<CpuLatencyRequest> {
        if clock != Clock::Realtime {
            return None;
        }
        let us = match settings::rt_cpu_latency_us() {
            Ok(us) => us?,
            Err(e) => {
                tracing::warn!("{e:#}: ignored");
                return None;
            }
        };
        match Self::request(us) {
            Ok(r) => {
                tracing::info!("CPU latency request: {us} µs ({})", Self::DEVICE);
                Some(r)
            }
            Err(e) => {
                tracing::warn!(
                    "cannot request a CPU latency of {us} µs from {}: {e} (needs root); \
                     real-time wake-ups stay slow",
                    Self::DEVICE
                );
                None
            }
        }
    }

    /// A latency in whole µs, 0 or more (the device takes an `i32`).
    pub fn parse(v: &str) -> Option<i32> {
        settings::RT_CPU_LATENCY_US
            .parse_int(Some(v))
            .ok()
            .flatten()
            .map(|us| us as i32)
    }

    pub fn request(us: i32) -> std::io::Result<CpuLatencyRequest> {
        use std::io::Write;
        let mut f = std::fs::OpenOptions::new().write(true).open(Self::DEVICE)?;
        f.write_all(&us.to_ne_bytes())?;
        Ok(CpuLatencyRequest { _file: f, us })
    }
}

impl Runtime {
    /// Takes the real-time priority (and the chain's CPU) that `QUAD_RT_PRIORITY` and
    /// `QUAD_RT_PIN` ask for, once, as the process's loop starts ([`go_realtime`]): after its
    /// topics are open, so that a stage started in flight opens them beside the chain instead
    /// of ahead of it. [`Runtime::run_phase`] calls it; a loop of its own (the real-time plant)
    /// calls it before its first tick.
    pub fn enter_realtime(&mut self) {
        if std::mem::take(&mut self.realtime_due) {
            self.fifo = go_realtime(self.stage, self.clock);
        }
    }

    /// Back to the normal scheduler once the loop is over, before the ports close
    /// ([`leave_realtime`]): [`Runtime::finish`] calls it; a process that ends otherwise (the
    /// real-time plant, a loop that failed) calls it itself. Nothing if it never took SCHED_FIFO.
    pub fn leave_realtime(&mut self) {
        if std::mem::take(&mut self.fifo) {
            leave_realtime(self.stage);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_chain_is_dealt_over_the_cpus_in_turn() {
        // the control chain: plant, sensors, attitude, heightflow, controller, mixer
        let chain: [Stage; 6] = Stage::ALL[..6].try_into().unwrap();
        assert!(chain.iter().all(|s| !is_observer(*s)));
        let on = |cpus: &[usize]| chain.map(|s| chain_cpu(s, cpus));
        // 2 CPUs: every stage's consumer on the other CPU (attitude → controller excepted)
        assert_eq!(on(&[0, 1]), [0, 1, 0, 1, 0, 1].map(Some));
        // the CPUs the process may use, not 0..n
        assert_eq!(on(&[2, 5]), [2, 5, 2, 5, 2, 5].map(Some));
        assert_eq!(on(&[0, 1, 2, 3]), [0, 1, 2, 3, 0, 1].map(Some));
        // one CPU: nothing to deal; observers are never pinned so
        assert_eq!(on(&[3]), [None; 6]);
        for s in [Stage::Recorder, Stage::Monitor, Stage::Supervisor] {
            assert_eq!(chain_cpu(s, &[0, 1]), None);
        }
    }
    #[test]
    fn cpu_latency_values_are_whole_microseconds_not_below_zero() {
        assert_eq!(CpuLatencyRequest::parse("0"), Some(0));
        assert_eq!(CpuLatencyRequest::parse(" 20 "), Some(20));
        assert_eq!(CpuLatencyRequest::parse("-1"), None);
        assert_eq!(CpuLatencyRequest::parse("1.5"), None);
        assert_eq!(CpuLatencyRequest::parse("fast"), None);
        // outside real time nothing is requested, whatever the environment says
        assert!(CpuLatencyRequest::from_env(Clock::Lockstep).is_none());
    }
}
