//! How the lockstep chain hands a tick on when its processes share one CPU (the recording split,
//! `QUAD_PIN_STAGES`): by **sleeping** on the doorbell (the consumer waits on its futex and the
//! producer's ring wakes it), or by **yielding** (the consumer polls its inputs for up to
//! [`crate::SPIN_LOCKSTEP_US`] and gives the CPU away between polls, so the producer's ring is
//! one atomic add and no system call; after that it sleeps on the doorbell as before).
//!
//! Which is cheaper depends on the host, not on our code. On an Intel Xeon guest a futex
//! hand-over on one CPU cost ~4.5–5.7 µs a turn and yielding lost. On an AMD EPYC guest a
//! shared-memory futex wait and wake cost more than a switch by `sched_yield`, and yielding made
//! a recording pipeline 1.4–1.7× as fast. A probe that passes a token around six bare processes
//! on one CPU picks the wrong one there (a yielding hop
//! 8–12 µs against 7–10 µs sleeping: bare processes that all poll make ~4 switches a hop, the
//! real chain ~1), so the pipeline measures itself: the plant, which owns the tick, flies
//! blocks of [`BLOCK`] ticks with each hand-over in turn ([`Tuner`]), keeps the faster, and
//! looks again every [`RECHECK`] ticks. It sets the choice in the doorbells' control word
//! ([`crate::bell::Bells::handover`]), which every stage reads before it waits.
//!
//! `QUAD_HANDOVER=sleep` or `yield` fixes the choice (no measuring); `auto` (or unset) is the
//! default. The choice changes only speed: a lockstep run is bit-identical either way.

use anyhow::{anyhow, Result};

/// The environment variable that fixes the hand-over (`sleep`, `yield`; `auto`: measured).
pub const VAR: &str = crate::settings::HANDOVER.name;

/// The hand-over on a shared CPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Handover {
    /// Sleep on the doorbell (futex wait / wake).
    Sleep,
    /// Poll the inputs yielding the CPU, then sleep on the doorbell.
    Yield,
}

impl Handover {
    pub fn name(self) -> &'static str {
        match self {
            Handover::Sleep => "sleep",
            Handover::Yield => "yield",
        }
    }

    pub fn parse(s: &str) -> Option<Handover> {
        match s {
            "sleep" => Some(Handover::Sleep),
            "yield" => Some(Handover::Yield),
            _ => None,
        }
    }

    /// The value of the doorbells' control word (0, never written: sleep).
    pub fn word(self) -> u32 {
        match self {
            Handover::Sleep => 0,
            Handover::Yield => 1,
        }
    }

    pub fn from_word(w: u32) -> Handover {
        if w == 1 {
            Handover::Yield
        } else {
            Handover::Sleep
        }
    }

    fn other(self) -> Handover {
        match self {
            Handover::Sleep => Handover::Yield,
            Handover::Yield => Handover::Sleep,
        }
    }
}

/// What a process uses: `Some` when `QUAD_HANDOVER` fixes it, `None` to follow the plant's
/// measurement (unset or `auto`). An unknown value is an error naming the choices (the launcher
/// checks it before it starts anything, and [`crate::Runtime::new`] refuses a process with one).
pub fn fixed() -> Result<Option<Handover>> {
    match crate::settings::handover()? {
        "auto" => Ok(None),
        w => Handover::parse(w)
            .map(Some)
            .ok_or_else(|| anyhow!("{VAR}=`{w}`: not a hand-over")),
    }
}

/// Ticks a block with one hand-over lasts.
pub const BLOCK: u64 = 250;
/// Ticks before the first measurement (start-up: the observers' first drains, page faults).
pub const WARMUP: u64 = 500;
/// Ticks from one measurement to the next (50 s of sim): the host's load may change.
pub const RECHECK: u64 = 25_000;
/// The other hand-over is taken only when its ticks are this much faster (hysteresis: noise
/// does not flip it back and forth).
pub const MARGIN: f64 = 0.95;

/// The plant's measurement of the two hand-overs: blocks of [`BLOCK`] ticks flown with the
/// other hand-over, the current one, the other, the current one; each side's faster block
/// counts (a stall of the recorder spoils one block, not the choice). Pure: fed the wall clock
/// at each tick.
#[derive(Debug, Clone)]
pub struct Tuner {
    /// The hand-over chosen (flown outside the measurements).
    chosen: Handover,
    /// The hand-over flown now.
    flying: Handover,
    next_measurement: u64,
    /// During a measurement: the block (0–3) and where it started (tick, ns).
    block: Option<(usize, u64, u64)>,
    /// Fastest block of this measurement, ns per tick: [sleep, yield].
    best: [f64; 2],
    /// The last measurement's result, ns per tick: [sleep, yield].
    pub last: Option<[f64; 2]>,
    pub measurements: u32,
}

/// A change for the pipeline, or a measurement's result to report.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Event {
    /// Fly this hand-over from now on (a block of a measurement, or its outcome).
    Fly(Handover),
    /// A measurement ended: the chosen hand-over and ns per tick [sleep, yield]; `Fly` is
    /// implied when the chosen one differs from the one flown.
    Measured(Handover, [f64; 2]),
}

impl Default for Tuner {
    fn default() -> Self {
        Tuner {
            chosen: Handover::Sleep,
            flying: Handover::Sleep,
            next_measurement: WARMUP,
            block: None,
            best: [f64::INFINITY; 2],
            last: None,
            measurements: 0,
        }
    }
}

fn side(h: Handover) -> usize {
    match h {
        Handover::Sleep => 0,
        Handover::Yield => 1,
    }
}

impl Tuner {
    /// The hand-over chosen so far.
    pub fn chosen(&self) -> Handover {
        self.chosen
    }

    /// The hand-over to fly now.
    pub fn flying(&self) -> Handover {
        self.flying
    }

    /// Whether [`Tuner::observe`] has something to do at `tick` (a block starts or ends): the
    /// plant reads the clock only then.
    pub fn due(&self, tick: u64) -> bool {
        match self.block {
            None => tick >= self.next_measurement,
            Some((_, t0, _)) => tick >= t0 + BLOCK,
        }
    }

    /// Called as tick `tick` starts, at wall time `now_ns`.
    pub fn observe(&mut self, tick: u64, now_ns: u64) -> Option<Event> {
        let order = [
            self.chosen.other(),
            self.chosen,
            self.chosen.other(),
            self.chosen,
        ];
        match self.block {
            None if tick >= self.next_measurement => {
                self.best = [f64::INFINITY; 2];
                self.block = Some((0, tick, now_ns));
                self.fly(order[0])
            }
            None => None,
            Some((i, t0, ns0)) if tick >= t0 + BLOCK => {
                let per_tick = now_ns.saturating_sub(ns0) as f64 / (tick - t0) as f64;
                let s = side(order[i]);
                self.best[s] = self.best[s].min(per_tick);
                if i + 1 < order.len() {
                    self.block = Some((i + 1, tick, now_ns));
                    return self.fly(order[i + 1]);
                }
                self.block = None;
                self.next_measurement = tick + RECHECK;
                self.measurements += 1;
                let other = self.chosen.other();
                if self.best[side(other)] < self.best[side(self.chosen)] * MARGIN {
                    self.chosen = other;
                }
                self.flying = self.chosen;
                self.last = Some(self.best);
                Some(Event::Measured(self.chosen, self.best))
            }
            Some(_) => None,
        }
    }

    fn fly(&mut self, h: Handover) -> Option<Event> {
        let changed = h != self.flying;
        self.flying = h;
        changed.then_some(Event::Fly(h))
    }
}

/// The lifecycle text of a measurement (the launcher reads it back: [`parse_report`]).
pub fn report_text(chosen: Handover, ns_per_tick: [f64; 2]) -> String {
    format!(
        "handover={} sleep_tick_us={:.1} yield_tick_us={:.1}",
        chosen.name(),
        ns_per_tick[0] / 1e3,
        ns_per_tick[1] / 1e3
    )
}

/// (chosen, µs per tick sleeping, yielding) from [`report_text`].
pub fn parse_report(text: &str) -> Option<(Handover, f64, f64)> {
    let get = |k: &str| {
        text.split_whitespace()
            .find_map(|kv| kv.strip_prefix(k)?.strip_prefix('='))
    };
    Some((
        Handover::parse(get("handover")?)?,
        get("sleep_tick_us")?.parse().ok()?,
        get("yield_tick_us")?.parse().ok()?,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Flies `ticks` ticks that cost `cost(h)` ns each under hand-over `h`; returns the events.
    fn fly(
        t: &mut Tuner,
        from: u64,
        ticks: u64,
        now: &mut u64,
        cost: impl Fn(Handover) -> u64,
    ) -> Vec<(u64, Event)> {
        let mut ev = vec![];
        for k in from..from + ticks {
            if let Some(e) = t.observe(k, *now) {
                ev.push((k, e));
            }
            *now += cost(t.flying());
        }
        ev
    }

    #[test]
    fn a_faster_yield_is_found_and_kept_and_a_slower_one_is_dropped() {
        let mut t = Tuner::default();
        let mut now = 1_000_000;
        // yielding 40 µs a tick, sleeping 60
        let cost = |h| if h == Handover::Yield { 40_000 } else { 60_000 };
        let ev = fly(&mut t, 0, WARMUP + 4 * BLOCK + 10, &mut now, cost);
        assert_eq!(ev[0], (WARMUP, Event::Fly(Handover::Yield)));
        assert_eq!(t.chosen(), Handover::Yield);
        assert_eq!(t.flying(), Handover::Yield);
        match ev.last().unwrap().1 {
            Event::Measured(h, [s, y]) => {
                assert_eq!(h, Handover::Yield);
                assert_eq!((s, y), (60_000.0, 40_000.0));
            }
            e => panic!("{e:?}"),
        }
        // four blocks: yield, sleep, yield, sleep, then the choice
        let flips: Vec<u64> = ev.iter().map(|(k, _)| *k).collect();
        assert_eq!(
            flips,
            vec![
                WARMUP,
                WARMUP + BLOCK,
                WARMUP + 2 * BLOCK,
                WARMUP + 3 * BLOCK,
                WARMUP + 4 * BLOCK
            ]
        );
        // the host changes: yielding gets slow; the next measurement goes back to sleeping
        let from = WARMUP + 4 * BLOCK + 10;
        let slow_yield = |h| if h == Handover::Yield { 90_000 } else { 60_000 };
        fly(&mut t, from, RECHECK + 4 * BLOCK, &mut now, slow_yield);
        assert_eq!(t.chosen(), Handover::Sleep);
        assert_eq!(t.measurements, 2);
    }

    #[test]
    fn a_small_difference_or_one_stalled_block_changes_nothing() {
        let mut t = Tuner::default();
        let mut now = 0;
        // yield 3 % faster: inside the margin
        fly(&mut t, 0, WARMUP + 4 * BLOCK + 1, &mut now, |h| {
            if h == Handover::Yield {
                58_200
            } else {
                60_000
            }
        });
        assert_eq!(t.chosen(), Handover::Sleep);
        assert_eq!(t.flying(), Handover::Sleep);
        // a stall in one sleeping block does not make yielding look faster
        let mut t = Tuner::default();
        let mut now = 0;
        let mut k = 0;
        while k < WARMUP + 4 * BLOCK + 1 {
            t.observe(k, now);
            now += 60_000;
            if k == WARMUP + BLOCK + 7 {
                now += 50_000_000; // the recorder held the plant up for 50 ms
            }
            k += 1;
        }
        assert_eq!(t.chosen(), Handover::Sleep);
    }

    #[test]
    fn due_says_when_observe_acts() {
        let mut t = Tuner::default();
        for k in 0..WARMUP + 5 * BLOCK {
            let due = t.due(k);
            let acted = t.observe(k, k * 50_000).is_some();
            // every block boundary changes the hand-over or reports; nothing happens elsewhere
            assert_eq!(due, acted, "tick {k}");
        }
    }

    #[test]
    fn the_report_round_trips_and_names_parse() {
        let text = report_text(Handover::Yield, [61_234.0, 40_010.0]);
        assert_eq!(parse_report(&text), Some((Handover::Yield, 61.2, 40.0)));
        assert_eq!(parse_report("late=3"), None);
        for h in [Handover::Sleep, Handover::Yield] {
            assert_eq!(Handover::parse(h.name()), Some(h));
            assert_eq!(Handover::from_word(h.word()), h);
        }
        assert_eq!(Handover::parse("spin"), None);
    }
}
