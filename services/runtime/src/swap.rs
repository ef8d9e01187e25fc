//! Hot-swap: a new instance of a stage starts beside the old one as a **shadow**: it takes its
//! state from the old instance's last published output, steps on the same inputs with its
//! outputs held back, compares them with the old instance's, and once it has stepped
//! [`IN_STEP_TICKS`] ticks in step and has no input waiting, announces
//! [`lifecycle::SWAP_READY`]. The old instance answers before its next step with
//! [`lifecycle::SWAP`] carrying the hand-over tick `H` (the first tick it did not step) and
//! exits; the new one sends its held outputs of ticks `>= H` and goes live. In lockstep no tick
//! is lost or stepped twice, and with the same binary and parameters the trajectory is
//! bit-identical to a run without the swap.

use crate::ports::Input;
use crate::runtime::Runtime;
use crate::wake::Wake;
use anyhow::Result;
use ipc_types::{as_bytes, lifecycle, Message, StageStatus};
use std::cell::RefCell;
use std::collections::VecDeque;

/// Ticks the shadow must have stepped and compared before it may take over.
pub const IN_STEP_TICKS: u64 = 50;

/// The old instance's side: notices a shadow's SWAP_READY addressed to it.
pub struct Retire {
    life: Input<StageStatus>,
}

impl Retire {
    pub fn new(rt: &Runtime) -> Result<Retire> {
        Ok(Retire {
            life: rt.subscriber::<StageStatus>(64, 0)?,
        })
    }
    pub fn waker(&self) -> &dyn Wake {
        &self.life
    }
    /// Call before stepping: when a shadow of this instance is ready, publishes the
    /// hand-over (the next tick) and returns true; the caller must then stop without
    /// stepping again.
    pub fn check(&self, rt: &mut Runtime) -> Result<bool> {
        while let Some(m) = self.life.take()? {
            if m.event == lifecycle::SWAP_READY
                && m.stage == rt.stage as u64
                && m.status as u64 == rt.instance
                && rt.steps() > 0
            {
                let h = rt.last_tick() + 1;
                let text = format!("to {} at {h}", m.header.instance_id);
                rt.lifecycle(lifecycle::SWAP, h as i64, &text);
                tracing::info!(
                    "{}: handing over to instance {} at tick {h}",
                    rt.stage.name(),
                    m.header.instance_id
                );
                return Ok(true);
            }
        }
        Ok(false)
    }
}

struct State<S> {
    /// The old instance's outputs not yet compared.
    seen: VecDeque<S>,
    /// Ours, not yet compared.
    mine: VecDeque<S>,
    started_at: Option<u64>,
    compared: u64,
    identical: u64,
    max_diff: f64,
    ready: bool,
    lost: u64,
}

/// The new instance's side.
pub struct Shadow<S: Message> {
    pub old: u64,
    watch: Input<S>,
    life: Input<StageStatus>,
    st: RefCell<State<S>>,
}

/// Bitwise equality of two messages, ignoring the transport fields (instance, sequence).
pub fn same<S: Message>(a: &S, b: &S) -> bool {
    let (mut a, mut b) = (*a, *b);
    for m in [&mut a, &mut b] {
        let h = m.header_mut();
        h.instance_id = 0;
        h.seq = 0;
    }
    as_bytes(&a) == as_bytes(&b)
}

/// Largest absolute difference of the f64 fields (a crude distance for the report).
fn diff<S: Message>(a: &S, b: &S) -> f64 {
    let (a, b) = (as_bytes(a), as_bytes(b));
    let words = a.len() / 8;
    (4..words) // skip the header (tick, sim time, instance, seq)
        .map(|i| {
            let x = f64::from_le_bytes(a[i * 8..i * 8 + 8].try_into().unwrap());
            let y = f64::from_le_bytes(b[i * 8..i * 8 + 8].try_into().unwrap());
            if x.is_finite() && y.is_finite() {
                (x - y).abs()
            } else {
                0.0
            }
        })
        .fold(0.0, f64::max)
}

impl<S: Message> Shadow<S> {
    /// Watches the old instance `old` (its state output `S` and the lifecycle topic).
    pub fn new(rt: &Runtime, old: u64) -> Result<Shadow<S>> {
        Ok(Shadow {
            old,
            watch: rt.subscriber::<S>(S::TOPIC.max_buffer, 1)?,
            life: rt.subscriber::<StageStatus>(64, 0)?,
            st: RefCell::new(State {
                seen: VecDeque::new(),
                mine: VecDeque::new(),
                started_at: None,
                compared: 0,
                identical: 0,
                max_diff: 0.0,
                ready: false,
                lost: 0,
            }),
        })
    }

    pub fn wakers(&self) -> [&dyn Wake; 2] {
        [&self.watch, &self.life]
    }

    fn drain(&self) -> Result<()> {
        let mut st = self.st.borrow_mut();
        while let Some(m) = self.watch.take()? {
            if m.header().instance_id == self.old {
                st.seen.push_back(m);
            }
        }
        if !st.ready {
            // nothing on the lifecycle topic concerns us before SWAP_READY (the old
            // instance's answer comes after it): emptied, so that its heartbeats do not
            // keep the run loop finding an input it never takes (a busy loop, which under
            // SCHED_FIFO on a pinned CPU would starve the old instance it waits for)
            while self.life.take()?.is_some() {}
        }
        while st.seen.len() > 4 * S::TOPIC.max_buffer {
            st.seen.pop_front();
        }
        Ok(())
    }

    /// Before the shadow has state: the newest output of the old instance, at tick `j`,
    /// for which `can_start(j)` says every input from `j + 1` on is at hand. The caller
    /// resumes from it and steps the inputs after `j`.
    pub fn start(&self, can_start: impl Fn(u64) -> bool) -> Result<Option<S>> {
        self.drain()?;
        let mut st = self.st.borrow_mut();
        let pick = st
            .seen
            .iter()
            .rev()
            .find(|m| can_start(m.header().tick))
            .copied();
        if let Some(m) = &pick {
            let j = m.header().tick;
            st.seen.retain(|x| x.header().tick > j);
            st.started_at = Some(j);
            tracing::info!("shadow: resumed from the old instance's output of tick {j}");
        }
        Ok(pick)
    }

    /// Whether the shadow has state.
    pub fn started(&self) -> bool {
        self.st.borrow().started_at.is_some()
    }

    /// Starts over (an input was lost while in shadow: the state is no longer exact).
    pub fn resync(&self) {
        let mut st = self.st.borrow_mut();
        tracing::warn!("shadow: input lost, resynchronising from the old instance");
        st.started_at = None;
        st.mine.clear();
        st.compared = 0;
        st.identical = 0;
    }

    /// Our state output of a tick (compared with the old instance's of the same tick).
    pub fn record(&self, mine: &S) {
        self.st.borrow_mut().mine.push_back(*mine);
    }

    fn compare(st: &mut State<S>) {
        loop {
            let (Some(a), Some(b)) = (st.mine.front(), st.seen.front()) else {
                break;
            };
            let (ta, tb) = (a.header().tick, b.header().tick);
            if ta < tb {
                st.mine.pop_front();
            } else if tb < ta {
                st.seen.pop_front();
            } else {
                st.compared += 1;
                if same(a, b) {
                    st.identical += 1;
                } else {
                    st.max_diff = st.max_diff.max(diff(a, b));
                }
                st.mine.pop_front();
                st.seen.pop_front();
            }
        }
    }

    /// After stepping: compares, announces SWAP_READY once in step and `caught_up` (no
    /// input waiting), and returns the hand-over tick once the old instance answered.
    pub fn poll(&self, rt: &mut Runtime, caught_up: bool, lost: u64) -> Result<Option<u64>> {
        self.drain()?;
        let mut st = self.st.borrow_mut();
        if lost > st.lost {
            st.lost = lost;
            if !st.ready {
                drop(st);
                self.resync();
                return Ok(None);
            }
            tracing::error!("shadow: input lost after SWAP_READY; taking over regardless");
        }
        Self::compare(&mut st);
        if !st.ready && st.started_at.is_some() && st.compared >= IN_STEP_TICKS && caught_up {
            st.ready = true;
            let text = format!(
                "{}/{} same, max diff {:.3e}",
                st.identical, st.compared, st.max_diff
            );
            tracing::info!(
                "{}: in step with instance {} ({text}); ready",
                rt.stage.name(),
                self.old
            );
            rt.lifecycle(lifecycle::SWAP_READY, self.old as i64, &text);
        }
        if !st.ready {
            return Ok(None);
        }
        while let Some(m) = self.life.take()? {
            if m.event == lifecycle::SWAP
                && m.stage == rt.stage as u64
                && m.header.instance_id == self.old
            {
                return Ok(Some(m.status as u64));
            }
            if m.event == lifecycle::EXIT
                && m.stage == rt.stage as u64
                && m.header.instance_id == self.old
            {
                anyhow::bail!("the instance being replaced exited without handing over");
            }
        }
        Ok(None)
    }

    /// (compared, identical) so far.
    pub fn counts(&self) -> (u64, u64) {
        let st = self.st.borrow();
        (st.compared, st.identical)
    }
}
