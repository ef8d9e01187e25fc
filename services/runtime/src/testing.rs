//! Helpers shared by the unit tests.

use crate::{Clock, CommonArgs};
use ipc_types::{Header, ImuCal};

/// An IMU sample of `tick`.
pub(crate) fn at(tick: u64) -> ImuCal {
    ImuCal {
        header: Header::at(tick),
        ..Default::default()
    }
}

/// A lockstep process's arguments in the test pipeline `pipeline`.
pub(crate) fn lockstep_args(pipeline: &str, instance: u64) -> CommonArgs {
    CommonArgs {
        pipeline: pipeline.to_string(),
        clock: Clock::Lockstep,
        instance,
    }
}
