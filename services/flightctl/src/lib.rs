//! `flightctl`: the launcher and tools of the flight stack, and the in-process harness.

pub mod harness;
pub mod trace;

pub use harness::{fly, RunSpec, Stack, TickOut};
pub use trace::{Metrics, Trace};
