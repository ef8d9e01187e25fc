//! Placeholder: being written (see services/experiments/src/lib.rs for the phase list).

use crate::{report::Section, Ctx};
use anyhow::Result;

pub fn run(_ctx: &Ctx) -> Result<Section> {
    anyhow::bail!("experiment `imu` is not written yet")
}
