//! The rows of one hop between two processes: raw iceoryx2 ping-pong (event + WaitSet,
//! busy-poll, futex doorbells on one CPU) and the same through the stage runtime.

use super::lockstep::NO_SPIN;
use super::pingpong::{self, Mode};
use super::table::{fmt3, percentiles_us, row, Row};
use super::with_env;
use anyhow::Result;

/// The stages' placement in the recording split: one CPU, doorbells, no spin.
const ONE_CPU: &[(&str, &str)] = &[("QUAD_PIN_STAGES", "0")];

/// Ping-pong between two processes: the raw iceoryx2 baseline and our runtime.
pub(super) fn rows(quick: bool) -> Result<Vec<Row>> {
    let mut rows = Vec::new();
    let trips = if quick { 2_000 } else { 20_000 };
    // interleaved in rounds, so that load changes hit all three alike
    let (mut ev, mut poll, mut stage, mut spun) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut bell, mut belled) = (Vec::new(), Vec::new());
    for _ in 0..4 {
        ev.extend(pingpong::raw(trips / 4, Mode::Event)?);
        poll.extend(pingpong::raw(trips / 4, Mode::Poll)?);
        bell.extend(pingpong::raw(trips / 4, Mode::Bell)?);
        stage.extend(with_env(NO_SPIN, || {
            pingpong::stage_runtime(trips / 4, true)
        })?);
        spun.extend(pingpong::stage_runtime(trips / 4, false)?);
        belled.extend(with_env(ONE_CPU, || {
            pingpong::stage_runtime(trips / 4, false)
        })?);
    }
    let spun = percentiles_us(&mut spun, true);
    let (bell, belled) = (
        percentiles_us(&mut bell, true),
        percentiles_us(&mut belled, true),
    );
    let (ev, poll, stage) = (
        percentiles_us(&mut ev, true),
        percentiles_us(&mut poll, true),
        percentiles_us(&mut stage, true),
    );
    let note = format!(
        "p50 / p99 / max of round trip / 2, {trips} round trips; the two sides on CPUs 0 and 1"
    );
    rows.push(row(
        "raw iceoryx2 ping-pong, event + WaitSet",
        fmt3(ev),
        &note,
    ));
    rows.push(row("raw iceoryx2 ping-pong, busy-poll", fmt3(poll), &note));
    rows.push(row(
        "raw ping-pong, iceoryx2 samples + futex doorbell, one CPU",
        fmt3(bell),
        &format!(
            "p50 / p99 / max of round trip / 2, {trips} round trips; both sides on CPU 0 (SCHED_BATCH), as the recording split places the stages"
        ),
    ));
    rows.push(row(
        "per hop through the stage runtime",
        fmt3(stage),
        &format!(
            "same wake mechanism (QUAD_SPIN_US=0 QUAD_BELLS=0): Output::publish → Runtime::run wake → quad-stage constant steps and answers; {:.2}× raw p50, {:.2}× raw p99",
            stage[0] / ev[0],
            stage[1] / ev[1]
        ),
    ));
    rows.push(row(
        "per hop through the stage runtime, spin before block",
        fmt3(spun),
        &format!(
            "lockstep default on 2 CPUs: polls its inputs (yielding) up to {} µs, then sleeps on the doorbells; {:.2}× raw event p50, {:.2}× raw busy-poll p50",
            runtime::SPIN_LOCKSTEP_US,
            spun[0] / ev[0],
            spun[0] / poll[0]
        ),
    ));
    rows.push(row(
        "per hop through the stage runtime, doorbells on one CPU",
        fmt3(belled),
        &format!(
            "QUAD_PIN_STAGES=0 (the recording split): no spin, SCHED_BATCH, futex doorbells; {:.2}× raw doorbell p50, {:.2}× raw doorbell p99",
            belled[0] / bell[0],
            belled[1] / bell[1]
        ),
    ));
    Ok(rows)
}
