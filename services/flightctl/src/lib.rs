//! `flightctl`: the launcher and tools of the flight stack, and the in-process harness.

pub mod bench;
pub mod cmd;
pub mod harness;
pub mod launcher;
pub mod monitor;
pub mod replay;
pub mod topic;
pub mod trace;

pub use quad_client::{columns, command, swap as swap_request};

pub use harness::{fly, RunSpec, Stack, TickOut};
pub use trace::{Metrics, Trace};

/// Loads a plant truth profile by name (`course`, `mismatch`) or path.
pub fn load_profile(v: &str) -> anyhow::Result<plant::Profile> {
    plant::Profile::named(v)
}
