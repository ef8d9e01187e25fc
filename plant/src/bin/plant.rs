//! The plant process: publishes tick k's sensors and ground truth, then, in lockstep, integrates
//! only once the motor command derived from tick k has arrived (and no observer is more than
//! OBSERVER_WINDOW ticks behind); in real time it is paced by absolute sleeps and uses commands
//! as they arrive, counting late ones.

use anyhow::{Context, Result};
use clap::Parser;
use ipc_types::*;
use plant::{Frame, Plant, PlantOptions, Profile, Rig};
use runtime::{Clock, CommonArgs, Next, Output, Runtime};
use std::collections::HashMap;
use std::time::Duration;

#[derive(Debug, Parser)]
#[command(
    name = "plant",
    about = "The physics plant of the quadrotor flight stack"
)]
struct Cli {
    #[command(flatten)]
    common: CommonArgs,
    /// Seed of every random process (noise, bias).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Truth profile: `course`, `mismatch` or a TOML file.
    #[arg(long, default_value = "course")]
    vehicle: String,
    /// Turn every noise source off.
    #[arg(long)]
    no_noise: bool,
    /// free | stand | pendulum
    #[arg(long, default_value = "free")]
    rig: Rig,
    /// End the run after this many ticks at the latest.
    #[arg(long, default_value_t = 500 * 600)]
    max_ticks: u64,
    /// Number of observers (monitor, recorder) the plant must not outrun in lockstep.
    #[arg(long, default_value_t = 0)]
    observers: usize,
    /// Real time: write the sensor→actuator latency (IMU of tick k published → command of
    /// tick k received, p50/p99/max) and the late/missed counts to this JSON file at exit.
    #[arg(long, env = "QUAD_PLANT_STATS")]
    stats: Option<std::path::PathBuf>,
    /// Real time: write every tick's sensor→actuator latency to this CSV file at exit
    /// (`tick,published_ns,latency_us`: when its IMU went out, CLOCK_MONOTONIC, and the
    /// latency, empty for a missed tick), to see when the tail happens.
    #[arg(long, env = "QUAD_PLANT_LATENCY_CSV")]
    latency_csv: Option<std::path::PathBuf>,
}

struct Outs {
    imu: Output<RawImu>,
    range: Output<Range>,
    flow: Output<Flow>,
    truth: Output<Truth>,
    tacho: Output<Tachometer>,
    battery: Output<Battery>,
}

impl Outs {
    fn refresh(&self) {
        self.imu.refresh();
        self.range.refresh();
        self.flow.refresh();
        self.truth.refresh();
        self.battery.refresh();
    }

    fn publish(&mut self, f: &Frame, last: bool) -> Result<()> {
        if let Some(r) = f.range {
            self.range.publish(r)?;
        }
        if let Some(fl) = f.flow {
            self.flow.publish(fl)?;
        }
        if let Some(t) = f.tacho {
            self.tacho.publish(t)?;
        }
        if let Some(b) = f.battery {
            self.battery.publish(b)?;
        }
        let mut truth = f.truth;
        if last {
            truth.events |= truth_events::END;
        }
        self.truth.publish(truth)?;
        // the IMU last: it starts the chain, and every secondary of this tick is already out
        self.imu.publish(f.imu)
    }
}

fn main() {
    runtime::init_logging();
    let cli = Cli::parse();
    if let Err(e) = run(&cli) {
        eprintln!("plant: error: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: &Cli) -> Result<()> {
    let profile =
        Profile::named(&cli.vehicle).with_context(|| format!("truth profile `{}`", cli.vehicle))?;
    let mut plant = Plant::new(
        profile,
        PlantOptions {
            seed: cli.seed,
            noise: !cli.no_noise,
            rig: cli.rig,
        },
    );
    let mut rt = Runtime::new(Stage::Plant, &cli.common)?;
    let mut outs = Outs {
        imu: rt.publisher()?,
        range: rt.publisher()?,
        flow: rt.publisher()?,
        truth: rt.publisher()?,
        tacho: rt.publisher()?,
        battery: rt.publisher()?,
    };
    let motor = rt.subscriber::<MotorPwm>(64, 0)?;
    let acks = rt.subscriber::<ObserverAck>(256, 0)?;
    match cli.common.clock {
        Clock::Lockstep => lockstep(&mut rt, &mut plant, &mut outs, &motor, &acks, cli),
        Clock::Realtime => realtime(&mut rt, &mut plant, &mut outs, &motor, &acks, cli),
    }
}

/// How long the lockstep plant waits for an observer that stopped acknowledging before it
/// checks whether the observer's process is still there.
const OBSERVER_GRACE: Duration = Duration::from_secs(2);
/// How long it waits for one that is alive but does not come round (a starved recorder loses
/// nothing meanwhile; a hung one stops holding the run up).
const OBSERVER_PATIENCE: Duration = Duration::from_secs(60);

fn done(plant: &Plant, cmd: Option<&MotorPwm>, max_ticks: u64) -> bool {
    plant.ended()
        || cmd.is_some_and(|c| c.flags & motor_flags::MISSION_DONE != 0)
        || plant.tick() + 1 >= max_ticks
}

fn lockstep(
    rt: &mut Runtime,
    plant: &mut Plant,
    outs: &mut Outs,
    motor: &runtime::Input<MotorPwm>,
    acks: &runtime::Input<ObserverAck>,
    cli: &Cli,
) -> Result<()> {
    let mut observed: HashMap<u64, u64> = HashMap::new();
    let mut required = cli.observers;
    let mut blocked_since: Option<std::time::Instant> = None;
    // ticks at which the plant had its command but waited for an observer (the recorder or the
    // monitor) to catch up: how much the observers hold the pipeline back
    let mut held: u64 = 0;
    let mut held_for = Duration::ZERO;
    let mut published = false;
    let mut finished = false;
    let mut pending: Option<MotorPwm> = None;
    // the last liveness check of the observers holding the plant up, and the last warning (in
    // tens of seconds of waiting) about one that is alive but behind
    let mut last_liveness: Option<std::time::Instant> = None;
    let mut slow_warned = 0u64;
    let window = runtime::observer_window();
    // on the stages' shared CPU: measure the hand-over, and keep the faster (runtime::handover)
    let mut tuner = rt
        .follows_handover()
        .then(runtime::handover::Tuner::default);
    let observers_ok = |observed: &HashMap<u64, u64>, required: usize, tick: u64| {
        tick < window
            || (observed.len() >= required && observed.values().all(|a| a + window >= tick))
    };
    rt.run(&[motor, acks], Duration::from_millis(200), |rt| {
        while let Some(a) = acks.take()? {
            let e = observed.entry(a.header.instance_id).or_insert(0);
            *e = (*e).max(a.header.tick);
        }
        if finished {
            // wait (bounded by the supervisor) until every observer has the last sample
            let last = plant.tick();
            return Ok(if observed.len() >= required && observed.values().all(|a| *a >= last) {
                Next::Stop
            } else {
                Next::Continue
            });
        }
        if !published {
            outs.publish(plant.frame(), false)?;
            published = true;
        }
        let mut got = false;
        while let Some(m) = motor.take()? {
            got = true;
            if m.header.tick == plant.tick() {
                pending = Some(m);
            }
        }
        if !got && pending.is_none() {
            // waiting: hand history to any restarted consumer
            outs.refresh();
        }
        if let Some(cmd) = pending {
            let next = plant.tick() + 1;
            if !observers_ok(&observed, required, next) {
                if blocked_since.is_none() {
                    held += 1;
                }
                let since = *blocked_since.get_or_insert_with(std::time::Instant::now);
                let waited = since.elapsed();
                // after 2 s, once a second: an observer whose process is gone (killed) is
                // dropped and the plant flies on without it; one that is alive but slow (starved
                // of CPU) is waited for, up to OBSERVER_PATIENCE, so that it loses nothing
                if waited > OBSERVER_GRACE && last_liveness.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
                    last_liveness = Some(std::time::Instant::now());
                    // (a failed listing proves nothing: waited for, as if alive)
                    let alive = runtime::alive_observers(&cli.common.pipeline)
                        .map_err(|e| tracing::warn!("plant: {e:#}"))
                        .ok();
                    if let Some(alive) = &alive {
                        let before = observed.len();
                        observed.retain(|i, a| *a + window >= next || alive.contains(i));
                        let gone = before - observed.len();
                        // observers that never acknowledged: as many as are alive and unseen
                        let unseen = alive.iter().filter(|i| !observed.contains_key(i)).count();
                        required = required.saturating_sub(gone).min(observed.len() + unseen);
                        if gone > 0 {
                            tracing::warn!("plant: {gone} observer(s) stopped acknowledging at tick {next} and their process is gone; continuing without them");
                        }
                    }
                    // (once the plant may go on, the next turn adds the wait to `held_for`)
                    if !observers_ok(&observed, required, next) && waited > OBSERVER_PATIENCE {
                        let before = observed.len();
                        observed.retain(|_, a| *a + window >= next);
                        required = required.saturating_sub(before - observed.len()).min(observed.len());
                        tracing::warn!("plant: an observer alive but silent for {} s at tick {next}; continuing without it", waited.as_secs());
                    } else if waited.as_secs() / 10 > slow_warned {
                        slow_warned = waited.as_secs() / 10;
                        tracing::warn!("plant: waiting {} s at tick {next} for an observer that is alive but behind", waited.as_secs());
                    }
                }
                return Ok(Next::Continue);
            }
            last_liveness = None;
            slow_warned = 0;
            if let Some(t) = blocked_since.take() {
                held_for += t.elapsed();
            }
            pending = None;
            if done(plant, Some(&cmd), cli.max_ticks) {
                outs.truth.publish(Truth { events: plant.frame().truth.events | truth_events::END, ..plant.frame().truth })?;
                finished = true;
                return Ok(if cli.observers == 0 { Next::Stop } else { Next::Continue });
            }
            plant.step(&cmd.pwm);
            rt.stepped(plant.tick());
            if let Some(t) = tuner.as_mut() {
                handover_turn(rt, t, plant.tick());
            }
            let last = plant.ended();
            outs.publish(plant.frame(), last)?;
            if last {
                finished = true;
                return Ok(if cli.observers == 0 { Next::Stop } else { Next::Continue });
            }
        }
        Ok(Next::Continue)
    })?;
    tracing::info!(
        "plant: lockstep run ended at tick {} ({:.3} s sim); held up by observers at {held} ticks for {:.3} s",
        plant.tick(),
        plant.tick() as f64 * TICK_S,
        held_for.as_secs_f64()
    );
    Ok(())
}

/// A tick of the hand-over measurement: sets the hand-over the stages follow, and reports a
/// measurement's outcome on the lifecycle topic (the launcher's summary, the recording's log).
fn handover_turn(rt: &mut Runtime, t: &mut runtime::handover::Tuner, tick: u64) {
    use runtime::handover::{report_text, Event};
    if !t.due(tick) {
        return;
    }
    let Some(e) = t.observe(tick, runtime::pacing::now_ns()) else {
        return;
    };
    let Some(bells) = rt.bells() else {
        return;
    };
    match e {
        Event::Fly(h) => bells.set_handover(h),
        Event::Measured(h, ns) => {
            bells.set_handover(h);
            let text = report_text(h, ns);
            if t.measurements == 1 {
                tracing::info!("plant: hand-over measured at tick {tick}: {text}");
            } else {
                tracing::debug!("plant: hand-over measured at tick {tick}: {text}");
            }
            rt.lifecycle(lifecycle::HANDOVER, 0, &text);
        }
    }
}

fn realtime(
    rt: &mut Runtime,
    plant: &mut Plant,
    outs: &mut Outs,
    motor: &runtime::Input<MotorPwm>,
    _acks: &runtime::Input<ObserverAck>,
    cli: &Cli,
) -> Result<()> {
    use runtime::pacing::now_ns;
    use runtime::Wake;
    runtime::signals::install();
    rt.enter_realtime();
    rt.lifecycle(lifecycle::START, 0, "realtime");
    let t0 = now_ns() + 1_000_000;
    let mut cmd = MotorPwm::default();
    let (mut late, mut missed) = (0u64, 0u64);
    // sensor→actuator latency: IMU of tick k published → the command of tick k received
    let mut latency = Latency::default();
    // (published at, CLOCK_MONOTONIC ns; latency µs) per tick, with --latency-csv
    let mut per_tick: Option<Vec<(u64, Option<u32>)>> =
        cli.latency_csv.as_ref().map(|_| Vec::new());
    let spin = runtime::anticipation_ns(Clock::Realtime);
    // the plant sleeps on the mixer's doorbell (one futex wake per tick), or without doorbells
    // (QUAD_BELLS=0) on its iceoryx2 event
    let bell_topic = [ipc_types::topic_index(&ipc_types::MOTOR_PWM)];
    outs.publish(plant.frame(), false)?;
    // sensor samples published: the ticks a command is due for
    let mut published = 1u64;
    let mut published_at = now_ns();
    loop {
        let k = plant.tick();
        let deadline = t0 + (k + 1) * TICK_NS;
        // wait for the command of tick k until the tick's deadline, stamping its arrival; the
        // plant still applies it at the deadline (paced by absolute sleeps)
        let mut fresh = false;
        let mut lat_us = None;
        loop {
            // the mixer's doorbell count before the drain (no lost wake-up: see runtime::bell)
            let since = rt.bells().map(|b| b.snapshot(&bell_topic));
            while let Some(m) = motor.take()? {
                if m.header.tick == k {
                    if !fresh {
                        let ns = now_ns().saturating_sub(published_at);
                        latency.push(ns);
                        lat_us = Some((ns / 1000).min(u32::MAX as u64) as u32);
                    }
                    fresh = true;
                } else if m.header.tick + 1 == k {
                    late += 1;
                }
                cmd = m;
            }
            let now = now_ns();
            if fresh || now + 20_000 >= deadline || runtime::signals::terminated() {
                break;
            }
            if spin > 0 && now < published_at + spin {
                // QUAD_RT_SPIN_US: poll for the command a while before blocking
                if motor.pending() != Some(true) {
                    std::thread::yield_now();
                }
                continue;
            }
            match (rt.bells(), &since) {
                (Some(b), Some(since)) => {
                    let _ = b.wait_since(&bell_topic, since, deadline - now - 10_000);
                }
                _ => {
                    let _ = motor
                        .listener()
                        .timed_wait(|_| {}, Duration::from_nanos(deadline - now - 10_000));
                }
            }
        }
        // anticipating (the tuned profile): the command is in (or late), so the next tick's
        // loans, before the sleep to its deadline
        if spin > 0 {
            rt.prepare_outputs();
        }
        runtime::pacing::sleep_until(deadline);
        if runtime::signals::terminated() {
            break;
        }
        while let Some(m) = motor.take()? {
            if m.header.tick == k {
                fresh = true;
            } else if m.header.tick + 1 == k {
                late += 1;
            }
            cmd = m;
        }
        if !fresh {
            missed += 1;
        }
        if let Some(v) = per_tick.as_mut() {
            v.push((published_at, lat_us));
        }
        if done(plant, Some(&cmd), cli.max_ticks) {
            break;
        }
        plant.step(&cmd.pwm);
        rt.stepped(plant.tick());
        if plant.ended() {
            break;
        }
        outs.publish(plant.frame(), false)?;
        published += 1;
        published_at = now_ns();
    }
    // the normal scheduler for what is left (files, the teardown): none of it at the priority
    // of a chain that may still be stopping
    rt.leave_realtime();
    // the END sample tells the observers that the run is over
    let t = plant.frame().truth;
    outs.truth.publish(Truth {
        events: t.events | truth_events::END,
        ..t
    })?;
    let [p50, p99, max] = latency.percentiles_us();
    let text = format!("late={late} missed={missed} s2a_us={p50:.0}/{p99:.0}/{max:.0}");
    if let Some(path) = &cli.stats {
        let json = format!(
            "{{\"ticks\": {}, \"published\": {published}, \"late\": {late}, \"missed\": {missed}, \"sensor_to_actuator_us\": {{\"n\": {}, \"p50\": {p50:.2}, \"p99\": {p99:.2}, \"max\": {max:.2}}}}}\n",
            plant.tick(),
            latency.n()
        );
        if let Err(e) = std::fs::write(path, json) {
            tracing::warn!("plant: cannot write {}: {e}", path.display());
        }
    }
    if let (Some(path), Some(v)) = (&cli.latency_csv, &per_tick) {
        let mut csv = String::from("tick,published_ns,latency_us\n");
        for (k, (at, us)) in v.iter().enumerate() {
            match us {
                Some(us) => csv.push_str(&format!("{k},{at},{us}\n")),
                None => csv.push_str(&format!("{k},{at},\n")),
            }
        }
        if let Err(e) = std::fs::write(path, csv) {
            tracing::warn!("plant: cannot write {}: {e}", path.display());
        }
    }
    rt.lifecycle(lifecycle::EXIT, 0, &text);
    tracing::info!(
        "plant: real-time run ended at tick {}: {text}",
        plant.tick()
    );
    Ok(())
}

/// Latency samples as a log-linear histogram (1 µs bins below 1 ms, 100 µs bins above, up to
/// 1 s): fixed memory, however long the run.
struct Latency {
    fine: Vec<u64>,
    coarse: Vec<u64>,
    n: u64,
    max_ns: u64,
}

impl Default for Latency {
    fn default() -> Self {
        Latency {
            fine: vec![0; 1000],
            coarse: vec![0; 10_000],
            n: 0,
            max_ns: 0,
        }
    }
}

impl Latency {
    fn push(&mut self, ns: u64) {
        let us = ns / 1000;
        if us < 1000 {
            self.fine[us as usize] += 1;
        } else {
            self.coarse[((us / 100) as usize).min(9_999)] += 1;
        }
        self.n += 1;
        self.max_ns = self.max_ns.max(ns);
    }
    fn n(&self) -> u64 {
        self.n
    }
    /// The upper edge of the bin holding quantile `q`, µs.
    fn quantile_us(&self, q: f64) -> f64 {
        let want = ((self.n as f64 * q).ceil() as u64).max(1);
        let mut seen = 0;
        for (i, c) in self.fine.iter().enumerate() {
            seen += c;
            if seen >= want {
                return (i + 1) as f64;
            }
        }
        for (i, c) in self.coarse.iter().enumerate() {
            seen += c;
            if seen >= want {
                return ((i + 1) * 100) as f64;
            }
        }
        self.max_ns as f64 / 1e3
    }
    /// p50, p99, max in µs (zeros without samples).
    fn percentiles_us(&self) -> [f64; 3] {
        if self.n == 0 {
            return [0.0; 3];
        }
        [
            self.quantile_us(0.5),
            self.quantile_us(0.99),
            self.max_ns as f64 / 1e3,
        ]
    }
}
