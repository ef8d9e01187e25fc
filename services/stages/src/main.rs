//! `quad-stage STAGE`: the process of one stage of the stack. Each shell is the stage's pure
//! library plus the shared runtime: open inputs and outputs from the topic table, loop in the
//! WaitSet, join inputs by tick, step, publish.

use anyhow::Result;
use clap::Parser;
use ipc_types::*;
use quad_config::StackConfig;
use runtime::swap::{Retire, Shadow};
use runtime::{CommonArgs, Join, Next, Passive, Pending, Runtime, Wake};
use std::path::PathBuf;
use std::time::Duration;

mod poison;

#[derive(Debug, Parser)]
#[command(
    name = "quad-stage",
    about = "Runs one stage of the quadrotor flight stack"
)]
struct Cli {
    /// sensors | attitude | heightflow | controller | mixer (or `poison --topic NAME`: see
    /// `quad-stage poison --help`)
    stage: String,
    #[command(flatten)]
    common: CommonArgs,
    /// Folder with vehicle.toml and gains.toml.
    #[arg(long, env = "QUAD_CONFIG")]
    config: Option<PathBuf>,
    /// Override a configuration value, e.g. `--set attitude_estimator.rho=0.02`.
    #[arg(long = "set")]
    sets: Vec<String>,
    /// Folder with resume files of this stage (written by the supervisor when the previous
    /// instance died): the new instance continues from the last outputs.
    #[arg(long)]
    resume: Option<PathBuf>,
    /// Start as a hot-swap shadow of the running instance with this id: take its state from
    /// its last output, step in shadow until in step, then take over (set by the supervisor).
    #[arg(long)]
    shadow_of: Option<u64>,
    /// For the `constant` test stage: the PWM it answers every tick with.
    #[arg(long, default_value_t = 137.0)]
    pwm: f64,
}

/// Wake at least this often when no input arrives (heartbeat, shutdown checks).
const IDLE: Duration = Duration::from_millis(100);
/// Input buffer: room for the whole history a restarted instance asks for, and more.
const BUF: usize = 2 * RESUME_HISTORY;
/// Past samples asked for on connection: a restarted instance steps every input after its
/// predecessor's last output (`drop_before(done + 1)` skips the ones already handled).
const HISTORY: usize = RESUME_HISTORY;

fn main() {
    runtime::init_logging();
    if std::env::args().nth(1).as_deref() == Some("poison") {
        return poison::main(); // fault injector of the reliability tests (its own arguments)
    }
    let cli = Cli::parse();
    if let Err(e) = run(&cli) {
        eprintln!("quad-stage {}: error: {e:#}", cli.stage);
        std::process::exit(1);
    }
}

fn run(cli: &Cli) -> Result<()> {
    let dir = cli.config.clone().unwrap_or_else(StackConfig::default_dir);
    let cfg = StackConfig::load_dir(&dir)?.with_overrides(&cli.sets)?;
    if cli.stage == "constant" {
        // test stage: answers every raw IMU tick with a constant command, as the mixer would
        let mut rt = Runtime::new(Stage::Mixer, &cli.common)?;
        let pwm = cli.pwm;
        let answer = move |m: &RawImu| MotorPwm {
            header: m.header,
            pwm: [pwm; 4],
            ..Default::default()
        };
        return single::<RawImu, MotorPwm, _>(&mut rt, cli, Stage::Mixer, |_| answer);
    }
    let stage = Stage::from_name(&cli.stage)
        .filter(|s| {
            matches!(
                s,
                Stage::Sensors
                    | Stage::Attitude
                    | Stage::Heightflow
                    | Stage::Controller
                    | Stage::Mixer
            )
        })
        .ok_or_else(|| {
            anyhow::anyhow!(
                "unknown stage `{}` (sensors, attitude, heightflow, controller, mixer)",
                cli.stage
            )
        })?;
    let mut rt = Runtime::new(stage, &cli.common)?;
    match stage {
        Stage::Sensors => single::<RawImu, ImuCal, _>(&mut rt, cli, stage, |prev| {
            let mut f = match prev {
                Some(p) => sensors::Frontend::resume(&cfg, p),
                None => sensors::Frontend::new(&cfg),
            };
            move |m: &RawImu| f.step(m)
        }),
        Stage::Attitude => single::<ImuCal, AttitudeEst, _>(&mut rt, cli, stage, |prev| {
            let mut e = match prev {
                Some(p) => attitude::Estimator::resume(&cfg, p),
                None => attitude::Estimator::new(&cfg),
            };
            move |m: &ImuCal| e.step(m)
        }),
        Stage::Heightflow => heightflow_shell(&mut rt, cli, &cfg),
        Stage::Controller => controller_shell(&mut rt, cli, &cfg),
        Stage::Mixer => mixer_shell(&mut rt, cli, &cfg),
        _ => unreachable!(),
    }
}

/// The last output of this stage's previous instance, if the supervisor saved one.
fn last<T: Message>(dir: Option<&std::path::Path>, stage: Stage) -> Result<Option<T>> {
    match dir {
        Some(d) => {
            let m = runtime::resume::load::<T>(d, stage)?;
            if let Some(m) = &m {
                tracing::info!("{}: resuming after tick {}", stage.name(), m.header().tick);
            }
            Ok(m)
        }
        None => Ok(None),
    }
}

/// Runs a stage's loop: as a shadow first when `shadow` is given (waking also on the old
/// instance's output and the lifecycle topic) until it takes over, then live until SIGTERM or
/// until a shadow of its own takes over. `body(rt, shadow)` drains the inputs and steps.
fn drive_phases<S: Message>(
    rt: &mut Runtime,
    inputs: &[&dyn Wake],
    retire: &Retire,
    shadow: Option<&Shadow<S>>,
    mut body: impl FnMut(&mut Runtime, Option<&Shadow<S>>) -> Result<Next>,
) -> Result<()> {
    rt.announce();
    let mut live: Vec<&dyn Wake> = inputs.to_vec();
    live.push(retire.waker());
    let mut terminated = false;
    if let Some(sh) = shadow {
        // (not the retire waker: a shadow retires only once live, and its lifecycle samples,
        // read only then, would keep the shadow's loop finding an input it never takes)
        let mut w = inputs.to_vec();
        w.extend(sh.wakers());
        terminated = rt.run_phase(&w, IDLE, |rt| body(rt, Some(sh)))?;
        if !terminated {
            let (n, same) = sh.counts();
            tracing::info!(
                "{}: took over from instance {} ({same}/{n} shadow outputs identical)",
                rt.stage.name(),
                sh.old
            );
        }
    }
    if !terminated {
        rt.run_phase(&live, IDLE, |rt| {
            if retire.check(rt)? {
                return Ok(Next::Stop); // a shadow took over
            }
            body(rt, None)
        })?;
    }
    rt.finish(0)
}

/// [`drive_phases`], and back to the normal scheduler when it fails too (the error's way out
/// closes the ports as well).
fn drive<S: Message>(
    rt: &mut Runtime,
    inputs: &[&dyn Wake],
    retire: &Retire,
    shadow: Option<&Shadow<S>>,
    body: impl FnMut(&mut Runtime, Option<&Shadow<S>>) -> Result<Next>,
) -> Result<()> {
    let r = drive_phases(rt, inputs, retire, shadow, body);
    if r.is_err() {
        rt.leave_realtime();
    }
    r
}

/// A stage's first state: from the supervisor's resume files, or none (a shadow takes it from
/// the old instance's output instead).
fn first<O: Message>(rt: &Runtime, cli: &Cli, stage: Stage) -> Result<Option<O>> {
    if cli.shadow_of.is_some() {
        return Ok(None);
    }
    let _ = rt;
    last::<O>(cli.resume.as_deref(), stage)
}

/// Opens the shadow side when this instance starts as a hot-swap shadow.
fn shadow_of<S: Message>(rt: &Runtime, cli: &Cli) -> Result<Option<Shadow<S>>> {
    cli.shadow_of
        .map(|old| Shadow::<S>::new(rt, old))
        .transpose()
}

/// A stage with one input and one output: step on every sample after the last tick its
/// previous instance handled. `make(prev)` builds the stage's logic from its last output (or
/// fresh). A sample that fails validation is counted and answered with the last good output
/// (this tick's stamp), so the pipeline keeps its rate and the consumer holds its state.
fn single<I: Message, O: Message, F: FnMut(&I) -> O>(
    rt: &mut Runtime,
    cli: &Cli,
    stage: Stage,
    make: impl Fn(Option<&O>) -> F,
) -> Result<()> {
    let input = rt.subscriber::<I>(BUF, HISTORY)?;
    let mut output = rt.publisher::<O>()?;
    let retire = Retire::new(rt)?;
    let shadow = shadow_of::<O>(rt, cli)?;
    if shadow.is_some() {
        output.hold();
    }
    let prev = first::<O>(rt, cli, stage)?;
    let mut done = prev.map(|p| p.header().tick);
    let mut logic = shadow.is_none().then(|| make(prev.as_ref()));
    let mut last_good = prev;
    let mut q = Pending::<I>::default();
    drive(rt, &[&input], &retire, shadow.as_ref(), |rt, sh| {
        let n = input.drain_into(&mut q)?;
        if let Some(sh) = sh {
            if !sh.started() {
                let Some(s) = sh.start(|j| q.front_tick().is_some_and(|f| f <= j + 1))? else {
                    return Ok(Next::Continue);
                };
                logic = Some(make(Some(&s)));
                done = Some(s.header().tick);
                last_good = Some(s);
            }
        }
        if let Some(d) = done {
            q.drop_before(d + 1);
        }
        let step = logic.as_mut().expect("state");
        while let Some(m) = q.pop() {
            let o = match m.validate() {
                Ok(()) => step(&m),
                Err(why) => {
                    rt.rejected(I::TOPIC.name, &why);
                    let mut o = last_good.unwrap_or_default();
                    *o.header_mut() = *m.header();
                    o
                }
            };
            last_good = Some(o);
            if let Some(sh) = sh {
                sh.record(&o);
            }
            output.publish(o)?;
            rt.stepped(m.header().tick);
        }
        if let Some(sh) = sh {
            if let Some(h) = sh.poll(rt, true, input.lost())? {
                output.release(h)?;
                return Ok(Next::Stop);
            }
            if !sh.started() {
                logic = None; // resynchronising
                done = None;
            }
        }
        if n == 0 {
            output.refresh();
        }
        Ok(Next::Continue)
    })
}

fn mixer_shell(rt: &mut Runtime, cli: &Cli, cfg: &StackConfig) -> Result<()> {
    let realtime = rt.clock == runtime::Clock::Realtime;
    let cmd_in = rt.subscriber::<ThrustMoments>(BUF, HISTORY)?;
    let batt_in = rt.subscriber::<Battery>(BUF, HISTORY)?;
    // real time: the plant's IMU is the failsafe's clock and the attitude estimate levels it
    // out (in lockstep the plant waits for every command: ages never grow)
    let clock_in = realtime
        .then(|| rt.subscriber::<RawImu>(BUF, 0))
        .transpose()?;
    let att_in = realtime
        .then(|| rt.subscriber::<AttitudeEst>(BUF, HISTORY))
        .transpose()?;
    let mut out = rt.publisher::<MotorPwm>()?;
    let retire = Retire::new(rt)?;
    let shadow = shadow_of::<MotorPwm>(rt, cli)?;
    if shadow.is_some() {
        out.hold();
    }
    let prev = first::<MotorPwm>(rt, cli, Stage::Mixer)?;
    let mut done = prev.map(|p| p.header.tick);
    let mut mixer = prev.map(|p| mixer::Mixer::resume(cfg, &p));
    if shadow.is_none() && mixer.is_none() {
        mixer = Some(mixer::Mixer::new(cfg));
    }
    let mut att: Option<AttitudeEst> = None;
    let mut q = Pending::<ThrustMoments>::default();
    let mut batt = Pending::<Battery>::default();
    let mut mode = mixer::Failsafe::Hold;
    let mut inputs: Vec<&dyn Wake> = vec![&cmd_in];
    let batt_wake = Passive(&batt_in);
    inputs.push(&batt_wake);
    if let (Some(c), Some(a)) = (&clock_in, &att_in) {
        inputs.push(c);
        inputs.push(a);
    }
    drive(rt, &inputs, &retire, shadow.as_ref(), |rt, sh| {
        // the command first: a battery sample of its tick went out before it
        let n = cmd_in.drain_into(&mut q)?;
        batt_in.drain_into(&mut batt)?;
        let mut atts = Vec::new();
        if let Some(att_in) = &att_in {
            while let Some(a) = att_in.take()? {
                if valid(rt, &a) {
                    att = Some(a);
                    atts.push(a);
                }
            }
        }
        let mut raws = Vec::new();
        if let Some(clock_in) = &clock_in {
            while let Some(c) = clock_in.take()? {
                raws.push(c);
            }
        }
        let now = raws.last().map(|c| c.header.tick);
        if let Some(sh) = sh {
            if !sh.started() {
                let at_hand = |p: Option<u64>, j: u64| p.is_some_and(|f| f <= j + 1);
                let (c, b) = (q.front_tick(), batt.front_tick());
                let Some(s) = sh.start(|j| at_hand(c, j) && at_hand(b, j))? else {
                    return Ok(Next::Continue);
                };
                mixer = Some(mixer::Mixer::resume(cfg, &s));
                done = Some(s.header.tick);
            }
        }
        if let Some(d) = done {
            q.drop_before(d + 1);
            // (and the battery samples the old instance has used: in real time a join takes
            // the newest sample up to the tick)
            batt.drop_before(d + 1);
        }
        let m = mixer.as_mut().expect("state");
        // the failsafe's fallback attitude: raw gyro first (the estimates look their tick up)
        raws.iter().for_each(|r| m.observe_gyro(r));
        atts.iter().for_each(|a| m.observe_attitude(a));
        while let Some(k) = q.front_tick() {
            let Join::Ready(b) = batt.join(k, rt.clock) else {
                break; // lockstep: a due battery sample has not arrived yet
            };
            let c = q.pop().unwrap();
            let b = b.filter(|m| valid(rt, m));
            let o = m.step(&c, b.as_ref());
            if let Err(why) = c.validate() {
                rt.rejected(ThrustMoments::TOPIC.name, &why);
            }
            if let Some(sh) = sh {
                sh.record(&o);
            }
            out.publish(o)?;
            rt.stepped(k);
        }
        if let Some(now) = now {
            let state = if m.flying() {
                m.failsafe_state(now)
            } else {
                mixer::Failsafe::Hold
            };
            if state != mode {
                tracing::warn!("mixer: failsafe {mode:?} -> {state:?} at tick {now}");
                rt.lifecycle(
                    lifecycle::FAILSAFE,
                    0,
                    &format!("{state:?} (commands stale)"),
                );
                mode = state;
            }
            if let Some(o) = m.failsafe(now, att.as_ref()) {
                out.publish(o)?;
            }
        }
        if let Some(sh) = sh {
            let lost = cmd_in.lost() + batt_in.lost();
            if let Some(h) = sh.poll(rt, q.is_empty(), lost)? {
                out.release(h)?;
                return Ok(Next::Stop);
            }
            if !sh.started() {
                mixer = None;
                done = None;
            }
        }
        if n == 0 {
            out.refresh();
        }
        Ok(Next::Continue)
    })
}

fn heightflow_shell(rt: &mut Runtime, cli: &Cli, cfg: &StackConfig) -> Result<()> {
    let att_in = rt.subscriber::<AttitudeEst>(BUF, HISTORY)?;
    let range_in = rt.subscriber::<Range>(BUF, HISTORY)?;
    let flow_in = rt.subscriber::<Flow>(BUF, HISTORY)?;
    let mut out = rt.publisher::<HeightEst>()?;
    let retire = Retire::new(rt)?;
    let shadow = shadow_of::<HeightEst>(rt, cli)?;
    if shadow.is_some() {
        out.hold();
    }
    let prev = first::<HeightEst>(rt, cli, Stage::Heightflow)?;
    let mut done = prev.map(|p| p.header.tick);
    let mut est = match (&prev, &shadow) {
        (Some(p), _) => Some(heightflow::Estimator::resume(cfg, p)),
        (None, None) => Some(heightflow::Estimator::new(cfg)),
        (None, Some(_)) => None,
    };
    let (mut att, mut range, mut flow) =
        (Pending::default(), Pending::default(), Pending::default());
    // it steps on the attitude estimate: the plant's range and flow of a tick come before it;
    // in lockstep it wakes only on the ticks where a height is due (it steps the attitude
    // estimates queued since then in one turn)
    let att_wake = runtime::OnDueTicks::new(&att_in, &ATTITUDE, &HEIGHT, rt);
    let inputs: [&dyn Wake; 3] = [&att_wake, &Passive(&range_in), &Passive(&flow_in)];
    drive(rt, &inputs, &retire, shadow.as_ref(), |rt, sh| {
        att_wake.watch(rt);
        let n = att_in.drain_into(&mut att)?
            + range_in.drain_into(&mut range)?
            + flow_in.drain_into(&mut flow)?;
        if let Some(sh) = sh {
            if !sh.started() {
                let at_hand = |p: Option<u64>, j: u64| p.is_some_and(|f| f <= j + 1);
                let (a, r, f) = (att.front_tick(), range.front_tick(), flow.front_tick());
                let Some(s) = sh.start(|j| at_hand(a, j) && at_hand(r, j) && at_hand(f, j))? else {
                    return Ok(Next::Continue);
                };
                est = Some(heightflow::Estimator::resume(cfg, &s));
                done = Some(s.header.tick);
            }
        }
        if n == 0 {
            out.refresh();
        }
        if let Some(d) = done {
            att.drop_before(d + 1);
            // and the range and flow samples the old instance has used (in real time a join
            // takes the newest sample up to the tick: one of tick <= d, left from the topic's
            // history, was applied a second time at d + 1, and the shadow was never in step)
            range.drop_before(d + 1);
            flow.drop_before(d + 1);
        }
        let e = est.as_mut().expect("state");
        while let Some(k) = att.front_tick() {
            // lockstep: both due samples at hand before either is taken
            if !(range.ready(k, rt.clock) && flow.ready(k, rt.clock)) {
                break;
            }
            let (Join::Ready(r), Join::Ready(f)) =
                (range.join(k, rt.clock), flow.join(k, rt.clock))
            else {
                unreachable!("both inputs were ready");
            };
            let a = att.pop().unwrap();
            // poisoned secondary samples count as absent; a poisoned attitude is skipped
            let r = r.filter(|m| valid(rt, m));
            let f = f.filter(|m| valid(rt, m));
            if valid(rt, &a) {
                if let Some(o) = e.step(&a, r.as_ref(), f.as_ref()) {
                    if let Some(sh) = sh {
                        sh.record(&o);
                    }
                    out.publish(o)?;
                }
            }
            rt.stepped(k);
        }
        if let Some(sh) = sh {
            let lost = att_in.lost() + range_in.lost() + flow_in.lost();
            if let Some(h) = sh.poll(rt, att.is_empty(), lost)? {
                out.release(h)?;
                return Ok(Next::Stop);
            }
            if !sh.started() {
                est = None;
                done = None;
            }
        }
        Ok(Next::Continue)
    })
}

/// Validates an input sample; a bad one is counted (and logged once per burst).
fn valid<T: Message>(rt: &mut Runtime, m: &T) -> bool {
    match m.validate() {
        Ok(()) => true,
        Err(why) => {
            rt.rejected(T::TOPIC.name, &why);
            false
        }
    }
}

/// A landing the commander decided on by itself, on the lifecycle topic (and in the log).
fn announce_landing(rt: &mut Runtime, sp: &Setpoint) {
    let (event, why) = match sp.land_reason {
        land_reason::LOW_BATTERY => (
            lifecycle::LOW_BATTERY,
            format!("landing: battery at {:.2} V", sp.battery_v),
        ),
        land_reason::FLOW_LOST => (
            lifecycle::FLOW_LOST,
            "landing: optical flow lost".to_string(),
        ),
        _ => return,
    };
    tracing::warn!("controller: {why} (tick {})", sp.header.tick);
    rt.lifecycle(event, sp.header.tick as i64, &why);
}

fn controller_shell(rt: &mut Runtime, cli: &Cli, cfg: &StackConfig) -> Result<()> {
    let att_in = rt.subscriber::<AttitudeEst>(BUF, HISTORY)?;
    let height_in = rt.subscriber::<HeightEst>(BUF, HISTORY)?;
    let batt_in = rt.subscriber::<Battery>(BUF, HISTORY)?;
    let mut sp_out = rt.publisher::<Setpoint>()?;
    let mut cmd_out = rt.publisher::<AttitudeCmd>()?;
    let mut tm_out = rt.publisher::<ThrustMoments>()?;
    let retire = Retire::new(rt)?;
    let shadow = shadow_of::<Setpoint>(rt, cli)?;
    if shadow.is_some() {
        sp_out.hold();
        cmd_out.hold();
        tm_out.hold();
    }
    let prev = first::<Setpoint>(rt, cli, Stage::Controller)?;
    let height0 = match &prev {
        Some(_) => last::<HeightEst>(cli.resume.as_deref(), Stage::Controller)?,
        None => None,
    };
    let mut done = prev.map(|p| p.header.tick);
    let mut ctl = match (&prev, &shadow) {
        (Some(p), _) => Some(controller::Controller::resume(cfg, p, height0.as_ref())),
        (None, None) => Some(controller::Controller::new(cfg)),
        (None, Some(_)) => None,
    };
    let mut last_good: Option<controller::Output> = None;
    let (mut att, mut height) = (Pending::default(), Pending::<HeightEst>::default());
    let mut batt = Pending::<Battery>::default();
    let mut wait_height = runtime::DueWait::new(rt.clock);
    // the reason the commander is landing, as last announced (a change is a lifecycle event)
    let mut reason = prev.map_or(land_reason::MISSION, |p| p.land_reason);
    let inputs: [&dyn Wake; 3] = [&att_in, &height_in, &Passive(&batt_in)];
    let r = drive(rt, &inputs, &retire, shadow.as_ref(), |rt, sh| {
        let n = att_in.drain_into(&mut att)? + height_in.drain_into(&mut height)?;
        // after the estimate: a battery sample of its tick went out before it
        batt_in.drain_into(&mut batt)?;
        if let Some(sh) = sh {
            if !sh.started() {
                // the old instance's last height at `j` must be at hand too: the sample of the
                // last tick <= j on which a height was due (the old instance's output of j can
                // arrive after our drain of the heights: resuming then from an older height
                // put the shadow 1e-6 off the old instance for good)
                let (a, h, hb) = (att.front_tick(), height.front_tick(), height.back_tick());
                let b = batt.front_tick();
                let due = |j: u64| {
                    (0..=j)
                        .rev()
                        .find(|t| HeightEst::TOPIC.due(*t))
                        .unwrap_or(0)
                };
                let Some(s) = sh.start(|j| {
                    a.is_some_and(|f| f <= j + 1)
                        && h.is_some_and(|f| f <= j)
                        && hb.is_some_and(|b| b >= due(j))
                        && b.is_some_and(|f| f <= j + 1)
                })?
                else {
                    return Ok(Next::Continue);
                };
                let j = s.header.tick;
                let h = height.newest_upto(j);
                ctl = Some(controller::Controller::resume(cfg, &s, h.as_ref()));
                done = Some(j);
                reason = s.land_reason;
            }
        }
        if n == 0 {
            sp_out.refresh();
            cmd_out.refresh();
            tm_out.refresh();
        }
        if let Some(d) = done {
            att.drop_before(d + 1);
            // the battery samples the old instance has used (real time joins the newest)
            batt.drop_before(d + 1);
        }
        let c = ctl.as_mut().expect("state");
        while let Some(k) = att.front_tick() {
            // real time: the height of a due tick, which heightflow computes beside us
            wait_height.wait(rt, &height_in, &mut height, k)?;
            // (both due inputs at hand before either is taken)
            if !(height.ready(k, rt.clock) && batt.ready(k, rt.clock)) {
                break;
            }
            let (Join::Ready(h), Join::Ready(b)) =
                (height.join(k, rt.clock), batt.join(k, rt.clock))
            else {
                unreachable!("both inputs were ready");
            };
            let a = att.pop().unwrap();
            let h = h.filter(|m| valid(rt, m));
            let b = b.filter(|m| valid(rt, m));
            let o = if valid(rt, &a) {
                c.step(&a, h.as_ref(), b.as_ref())
            } else {
                // a poisoned estimate: hold the last command, stamped with this tick
                let mut o = last_good.unwrap_or_default();
                o.setpoint.header = a.header;
                o.attitude_cmd.header = a.header;
                o.thrust_moments.header = a.header;
                o
            };
            last_good = Some(o);
            if o.setpoint.land_reason != reason && sh.is_none() {
                reason = o.setpoint.land_reason;
                announce_landing(rt, &o.setpoint);
            }
            if let Some(sh) = sh {
                sh.record(&o.setpoint);
            }
            sp_out.publish(o.setpoint)?;
            cmd_out.publish(o.attitude_cmd)?;
            // the mixer's input last, so that everything else of this tick is out first
            tm_out.publish(o.thrust_moments)?;
            rt.stepped(k);
        }
        if let Some(sh) = sh {
            let lost = att_in.lost() + height_in.lost();
            if let Some(h) = sh.poll(rt, att.is_empty(), lost)? {
                sp_out.release(h)?;
                cmd_out.release(h)?;
                tm_out.release(h)?;
                return Ok(Next::Stop);
            }
            if !sh.started() {
                ctl = None;
                done = None;
            }
        }
        Ok(Next::Continue)
    });
    let (waits, ran_out) = wait_height.counts();
    if rt.clock == runtime::Clock::Realtime {
        tracing::info!("controller: waited for a due height {waits} times ({ran_out} ran out)");
    }
    r
}
