//! The stage runtime every process of the pipeline is built on.
//!
//! * a **pipeline domain**: the pipeline name becomes iceoryx2's `global.prefix`, so two
//!   pipelines on one machine never see each other ([`domain_config`], [`sweep_shm`]);
//! * **services from the topic table only**: [`Runtime::publisher`] / [`Runtime::subscriber`]
//!   take a [`Message`](ipc_types::Message) type and open its topic with the table's QoS, plus
//!   an event service of the same name to wake consumers; a stale binary gets an error naming
//!   the topic and both layout versions;
//! * a **WaitSet loop** ([`Runtime::run`]) that sleeps until an input's event arrives, consumes
//!   the events and hands control to the stage, which drains its inputs fully; the plant and
//!   stages sleep on their inputs' futex **doorbells** instead ([`bell`]: the samples still
//!   travel over iceoryx2), in lockstep after a short poll when they have a CPU each, at once
//!   and under SCHED_BATCH when they share one (the recording split);
//! * the **lockstep join** ([`Pending`]): a stage with several inputs steps tick `k` only once
//!   every input the rate table says is due at `k` has arrived;
//! * **heartbeat and lifecycle** events on the lifecycle topic, **clean shutdown** on
//!   SIGINT/SIGTERM (the WaitSet returns a termination request), dead-node cleanup at start,
//!   `tracing` logs.
//!
//! # Where things are
//!
//! | file | what it holds |
//! | --- | --- |
//! | `args.rs` | [`Clock`] and [`CommonArgs`], the command line every process takes |
//! | `domain.rs` | the pipeline's iceoryx2 domain: prefix, configuration, management root, sweeps and listings of its files and nodes |
//! | `ports.rs` | [`Output`] and [`Input`], and how a [`Runtime`] opens them from the topic table |
//! | `wake.rs` | [`Wake`], [`Passive`], [`OnDueTicks`]: what wakes a stage; whether it has doorbells |
//! | `bell.rs` | the futex doorbells a stage sleeps on instead of the WaitSet |
//! | `handover.rs` | how the lockstep chain hands a tick on when it shares one CPU (sleep or yield), measured by the plant |
//! | `spin.rs` | polling before sleeping ([`spin_budget_ns`]) and real-time anticipation ([`anticipation_ns`], [`Schedule`]) |
//! | `join.rs` | the lockstep join ([`Pending`], [`Join`]) and the real-time wait for a due sample ([`DueWait`]) |
//! | `placement.rs` | CPU pinning, SCHED_BATCH / SCHED_FIFO, the chain's CPUs, [`CpuLatencyRequest`]: every `sched_*` and affinity call |
//! | `runtime.rs` | [`Runtime`] and its run loop ([`Runtime::run`], [`Runtime::run_phase`]) |
//! | `lifecycle.rs` | START, heartbeats, rejected inputs and EXIT on the lifecycle topic |
//! | `observer.rs` | the observers: their window ahead of the plant, batching ([`ObserverBatch`]), the end of a run |
//! | `signals.rs` | SIGINT/SIGTERM for loops outside a WaitSet ([`signals`]) |
//! | `pacing.rs` | the monotonic clock and absolute sleeps ([`pacing`]) |
//! | `resume.rs` | resume files of a restarted stage ([`resume`]) |
//! | `control.rs` | the supervisor's control service and its client ([`control`]) |
//! | `swap.rs` | hot swap: shadow and retiring instance ([`swap`]) |
//! | `settings.rs` | every environment variable the runtime reads, declared once ([`settings::ALL`]) and parsed strictly |
//! | `logging.rs` | [`init_logging`] |

pub mod args;
pub mod bell;
pub mod control;
pub mod domain;
pub mod handover;
pub mod join;
pub mod lifecycle;
pub mod logging;
pub mod observer;
pub mod pacing;
pub mod peek;
pub mod placement;
pub mod ports;
pub mod resume;
pub mod runtime;
pub mod settings;
pub mod signals;
pub mod spin;
pub mod swap;
pub mod wake;

pub use iceoryx2;

pub use args::{Clock, CommonArgs};
pub use domain::{
    alive_nodes, alive_observers, check_pipeline_name, domain_config, existing_type_name,
    expired_connection_buffer, iox_root, prefix_of, prepare_domain, restrict_shm, root_files,
    shm_files, sweep_if_only_global_mgmt, sweep_shm,
};
pub use join::{due_wait_ns, DueWait, Join, Pending};
pub use logging::init_logging;
pub use observer::{
    drain_until_complete, observer_buffer, observer_window, ObserverBatch, END_GRACE,
};
pub use placement::{
    allowed_cpus, chain_cpu, may_take_rt_priority, policy_name, rt_pin_chain, rt_priority_of,
    scheduling_of, thread_id, CpuLatencyRequest,
};
pub use ports::{Input, Output};
pub use runtime::{Next, Runtime, StageContext};
pub use settings::RT_TUNED;
pub use spin::{anticipation_ns, spin_budget_ns, Schedule, SPIN_LOCKSTEP_US};
pub use wake::{bells_enabled, OnDueTicks, Passive, Wake};

#[cfg(test)]
mod testing;
