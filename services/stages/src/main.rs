//! `quad-stage STAGE`: the process of one stage of the stack. Each is the stage's pure library
//! in the one shell of every stage ([`shell`]): open inputs and outputs from the stack table,
//! loop in the WaitSet, join inputs by tick, step, publish. What a stage does with its inputs
//! is in [`logic`].

use anyhow::Result;
use clap::Parser;
use ipc_types::*;
use logic::{stage_logic, WithLogic};
use quad_config::StackConfig;
use runtime::{CommonArgs, Runtime};
use shell::{StageLogic, Start};
use std::path::PathBuf;

mod io;
mod logic;
mod poison;
mod shell;

#[derive(Debug, Parser)]
#[command(
    name = "quad-stage",
    about = "Runs one stage of the quadrotor flight stack"
)]
struct Cli {
    /// A stage of the stack, or the `constant` test stage (or `poison --topic NAME`: see
    /// `quad-stage poison --help`)
    #[arg(value_parser = stage_names())]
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

/// The stages `quad-stage` runs: those of the stack table, and the `constant` test stage.
fn stage_names() -> clap::builder::PossibleValuesParser {
    let stack = STACK.iter().map(|s| s.name());
    clap::builder::PossibleValuesParser::new(stack.chain(["constant"]))
}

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

/// Runs a stage's logic in the shell, as the stage of its table entry.
struct Runner<'a> {
    cli: &'a Cli,
}

impl WithLogic for Runner<'_> {
    type R = Result<()>;
    fn with<L: StageLogic>(self, logic: L) -> Result<()> {
        let mut rt = Runtime::new(L::spec().stage, &self.cli.common)?;
        let start = Start {
            resume: self.cli.resume.as_deref(),
            shadow_of: self.cli.shadow_of,
        };
        shell::run(&mut rt, &start, logic)
    }
}

fn run(cli: &Cli) -> Result<()> {
    let dir = cli.config.clone().unwrap_or_else(StackConfig::default_dir);
    let cfg = StackConfig::load_dir(&dir)?.with_overrides(&cli.sets)?;
    if cli.stage == "constant" {
        // test stage: answers every raw IMU tick with a constant command, as the mixer would
        return Runner { cli }.with(logic::Constant::new(cli.pwm));
    }
    let stage = STACK
        .iter()
        .find(|s| s.name() == cli.stage)
        .expect("a name of the stack (the parser's choices)")
        .stage;
    stage_logic(stage, &cfg, Runner { cli })
        .unwrap_or_else(|| anyhow::bail!("{}: a stage of the table without a logic", cli.stage))
}
