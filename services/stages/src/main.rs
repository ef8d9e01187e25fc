//! `quad-stage STAGE`: the process of one stage of the stack. Each shell is the stage's pure
//! library plus the shared runtime: open inputs and outputs from the topic table, loop in the
//! WaitSet, join inputs by tick, step, publish.

use anyhow::Result;
use clap::Parser;
use ipc_types::*;
use quad_config::StackConfig;
use runtime::{CommonArgs, Join, Next, Pending, Runtime};
use std::path::PathBuf;
use std::time::Duration;

#[derive(Debug, Parser)]
#[command(
    name = "quad-stage",
    about = "Runs one stage of the quadrotor flight stack"
)]
struct Cli {
    /// sensors | attitude | heightflow | controller | mixer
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
    /// For the `constant` test stage: the PWM it answers every tick with.
    #[arg(long, default_value_t = 137.0)]
    pwm: f64,
}

/// Wake at least this often when no input arrives (heartbeat, shutdown checks).
const IDLE: Duration = Duration::from_millis(100);
const BUF: usize = 16;

fn main() {
    runtime::init_logging();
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
        return single::<RawImu, MotorPwm>(&mut rt, None, |m| MotorPwm {
            header: m.header,
            pwm: [pwm; 4],
            ..Default::default()
        });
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
    let resume = cli.resume.as_deref();
    match stage {
        Stage::Sensors => sensors_shell(&mut rt, &cfg, resume),
        Stage::Attitude => attitude_shell(&mut rt, &cfg, resume),
        Stage::Heightflow => heightflow_shell(&mut rt, &cfg, resume),
        Stage::Controller => controller_shell(&mut rt, &cfg, resume),
        Stage::Mixer => mixer_shell(&mut rt, &cfg, resume),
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

/// A stage with one input and one output: step on every sample after `done` (the last tick its
/// previous instance handled). The input asks for history, so a restarted instance gets the
/// sample its predecessor may have died on.
fn single<I: Message, O: Message>(
    rt: &mut Runtime,
    done: Option<u64>,
    mut step: impl FnMut(&I) -> O,
) -> Result<()> {
    let input = rt.subscriber::<I>(BUF, 1)?;
    let mut output = rt.publisher::<O>()?;
    rt.run(&[&input], IDLE, |rt| {
        let mut idle = true;
        while let Some(m) = input.take()? {
            idle = false;
            if done.is_some_and(|d| m.header().tick <= d) {
                continue;
            }
            let o = step(&m);
            output.publish(o)?;
            rt.stepped(m.header().tick);
        }
        if idle {
            output.refresh();
        }
        Ok(Next::Continue)
    })
}

fn sensors_shell(
    rt: &mut Runtime,
    cfg: &StackConfig,
    resume: Option<&std::path::Path>,
) -> Result<()> {
    let prev = last::<ImuCal>(resume, Stage::Sensors)?;
    let mut f = match &prev {
        Some(p) => sensors::Frontend::resume(cfg, p),
        None => sensors::Frontend::new(cfg),
    };
    single::<RawImu, ImuCal>(rt, prev.map(|p| p.header.tick), |m| f.step(m))
}

fn attitude_shell(
    rt: &mut Runtime,
    cfg: &StackConfig,
    resume: Option<&std::path::Path>,
) -> Result<()> {
    let prev = last::<AttitudeEst>(resume, Stage::Attitude)?;
    let mut e = match &prev {
        Some(p) => attitude::Estimator::resume(cfg, p),
        None => attitude::Estimator::new(cfg),
    };
    single::<ImuCal, AttitudeEst>(rt, prev.map(|p| p.header.tick), |m| e.step(m))
}

fn mixer_shell(
    rt: &mut Runtime,
    cfg: &StackConfig,
    resume: Option<&std::path::Path>,
) -> Result<()> {
    let prev = last::<MotorPwm>(resume, Stage::Mixer)?;
    let mut m = mixer::Mixer::new(cfg);
    single::<ThrustMoments, MotorPwm>(rt, prev.map(|p| p.header.tick), |c| m.step(c))
}

fn heightflow_shell(
    rt: &mut Runtime,
    cfg: &StackConfig,
    resume: Option<&std::path::Path>,
) -> Result<()> {
    let prev = last::<HeightEst>(resume, Stage::Heightflow)?;
    let done = prev.map(|p| p.header.tick);
    let mut est = match &prev {
        Some(p) => heightflow::Estimator::resume(cfg, p),
        None => heightflow::Estimator::new(cfg),
    };
    let att_in = rt.subscriber::<AttitudeEst>(BUF, 1)?;
    let range_in = rt.subscriber::<Range>(BUF, 1)?;
    let flow_in = rt.subscriber::<Flow>(BUF, 1)?;
    let mut out = rt.publisher::<HeightEst>()?;
    let (mut att, mut range, mut flow) =
        (Pending::default(), Pending::default(), Pending::default());
    rt.run(&[&att_in, &range_in, &flow_in], IDLE, |rt| {
        let n = att_in.drain_into(&mut att)?
            + range_in.drain_into(&mut range)?
            + flow_in.drain_into(&mut flow)?;
        if n == 0 {
            out.refresh();
        }
        if let Some(d) = done {
            att.drop_before(d + 1);
        }
        while let Some(k) = att.front_tick() {
            let (Join::Ready(r), Join::Ready(f)) =
                (range.join(k, rt.clock), flow.join(k, rt.clock))
            else {
                break; // lockstep: a due sample has not arrived yet
            };
            let a = att.pop().unwrap();
            if let Some(o) = est.step(&a, r.as_ref(), f.as_ref()) {
                out.publish(o)?;
            }
            rt.stepped(k);
        }
        Ok(Next::Continue)
    })
}

fn controller_shell(
    rt: &mut Runtime,
    cfg: &StackConfig,
    resume: Option<&std::path::Path>,
) -> Result<()> {
    let prev = last::<Setpoint>(resume, Stage::Controller)?;
    let height = last::<HeightEst>(resume, Stage::Controller)?;
    let mut ctl = match &prev {
        Some(p) => controller::Controller::resume(cfg, p, height.as_ref()),
        None => controller::Controller::new(cfg),
    };
    let done = prev.map(|p| p.header.tick);
    let att_in = rt.subscriber::<AttitudeEst>(BUF, 1)?;
    let height_in = rt.subscriber::<HeightEst>(BUF, 1)?;
    let mut sp_out = rt.publisher::<Setpoint>()?;
    let mut cmd_out = rt.publisher::<AttitudeCmd>()?;
    let mut tm_out = rt.publisher::<ThrustMoments>()?;
    let (mut att, mut height) = (Pending::default(), Pending::default());
    rt.run(&[&att_in, &height_in], IDLE, |rt| {
        if att_in.drain_into(&mut att)? + height_in.drain_into(&mut height)? == 0 {
            sp_out.refresh();
            cmd_out.refresh();
            tm_out.refresh();
        }
        if let Some(d) = done {
            att.drop_before(d + 1);
        }
        while let Some(k) = att.front_tick() {
            let Join::Ready(h) = height.join(k, rt.clock) else {
                break;
            };
            let a = att.pop().unwrap();
            let o = ctl.step(&a, h.as_ref());
            sp_out.publish(o.setpoint)?;
            cmd_out.publish(o.attitude_cmd)?;
            // the mixer's input last, so that everything else of this tick is out first
            tm_out.publish(o.thrust_moments)?;
            rt.stepped(k);
        }
        Ok(Next::Continue)
    })
}
