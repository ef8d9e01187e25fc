//! The plant: the world the stack flies in. A deterministic library ([`Plant`]) plus its process
//! (`src/bin/plant.rs`), which publishes sensors and ground truth and applies motor commands.
//!
//! The stack never reads the plant's truth profile; it flies on parameters it identified.

pub mod air;
pub mod battery;
pub mod family;
pub mod faults;
mod feet;
pub mod floor;
pub mod profile;
mod sensing;
pub mod sim;
pub mod spread;
pub mod streams;

pub use profile::{load_toml, parse_toml, Profile};
pub use sim::{Frame, Plant, PlantOptions, Rig};

#[cfg(test)]
mod tests;
#[cfg(test)]
mod tests_fidelity;
#[cfg(test)]
mod tests_world;
