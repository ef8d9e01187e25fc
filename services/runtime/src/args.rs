//! What every process of a pipeline is told on its command line (or in the environment): the
//! pipeline, the clock and its instance id.

use crate::settings;

/// How time advances.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Default)]
pub enum Clock {
    /// The plant waits for the command derived from each tick: reproducible bit for bit.
    #[default]
    Lockstep,
    /// The plant is paced by the wall clock and uses commands as they arrive.
    Realtime,
}

/// Arguments every process of a pipeline takes.
#[derive(Debug, Clone, clap::Args)]
pub struct CommonArgs {
    /// Pipeline name: the iceoryx2 domain (letters, digits and '-').
    #[arg(long, env = settings::PIPELINE.name, default_value = "quad")]
    pub pipeline: String,
    /// Clock mode.
    #[arg(long, env = settings::CLOCK.name, value_enum, default_value_t = Clock::Lockstep)]
    pub clock: Clock,
    /// Instance id of this process (unique per start; set by the supervisor).
    #[arg(long, env = settings::INSTANCE.name, default_value_t = 0)]
    pub instance: u64,
}
