//! `flightctl experiment ...` subcommands.

use crate::{report::Section, Ctx};
use anyhow::Result;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct ExperimentArgs {
    #[command(subcommand)]
    pub which: Which,
    /// Where figures and the report go.
    #[arg(long, global = true, default_value = "reports")]
    pub out: PathBuf,
    /// Plant truth profile to run against (`course`, `mismatch` or a TOML file).
    #[arg(long, global = true, default_value = "course")]
    pub vehicle: String,
    /// Folder with the stack's vehicle.toml and gains.toml.
    #[arg(long, global = true, env = "QUAD_CONFIG")]
    pub config: Option<PathBuf>,
    /// Shorter runs, fewer seeds.
    #[arg(long, global = true)]
    pub quick: bool,
    #[arg(long, global = true, default_value_t = 1)]
    pub seed: u64,
    /// `identify`: write the identified values into `<config>/vehicle.toml` (otherwise into
    /// `<out>/vehicle.toml`).
    #[arg(long, global = true)]
    pub write_config: bool,
}

#[derive(Debug, Clone, Copy, clap::Subcommand, PartialEq, Eq)]
pub enum Which {
    /// Phase 1: IMU noise with motors off and on, axis signs.
    Imu,
    /// Phase 2: PWM→speed on the motor stand, speed→thrust on the pendulum; writes vehicle.toml.
    Identify,
    /// Phase 3: gyro-only drift, complementary filter ρ, binary search for ρ.
    Attitude,
    /// Phase 4: 30° step response, instability doubling time, τ_rate oscillation.
    Control,
    /// Phase 5: tilt-corrected height, gyro-compensated flow.
    Heightflow,
    /// Phase 6: hover endurance over seeds, default vs tuned.
    Hover,
    /// Everything, then reports/REPORT.md.
    All,
}

pub fn run(args: &ExperimentArgs) -> Result<Vec<Section>> {
    let ctx = Ctx {
        out_dir: args.out.clone(),
        vehicle: args.vehicle.clone(),
        config_dir: args
            .config
            .clone()
            .unwrap_or_else(quad_config::StackConfig::default_dir),
        quick: args.quick,
        seed: args.seed,
    };
    std::fs::create_dir_all(&ctx.out_dir)?;
    let all = [
        Which::Imu,
        Which::Identify,
        Which::Attitude,
        Which::Control,
        Which::Heightflow,
        Which::Hover,
    ];
    let list: Vec<Which> = if args.which == Which::All {
        all.to_vec()
    } else {
        vec![args.which]
    };
    let mut sections = Vec::new();
    let mut failed: Vec<String> = Vec::new();
    for w in list {
        let s = match w {
            Which::Imu => crate::imu::run(&ctx),
            Which::Identify => crate::identify::run_with(
                &ctx,
                &crate::identify::Options {
                    write_config: args.write_config,
                },
            ),
            Which::Attitude => crate::attitude::run(&ctx),
            Which::Control => crate::control::run(&ctx),
            Which::Heightflow => crate::heightflow::run(&ctx),
            Which::Hover => crate::hover::run(&ctx),
            Which::All => unreachable!(),
        };
        match s {
            Ok(s) => {
                s.print();
                crate::report::write_section(&ctx.out_dir, &s)?;
                sections.push(s);
            }
            Err(e) if args.which == Which::All => {
                eprintln!("experiment {w:?}: error: {e:#}");
                failed.push(format!("{w:?}: {e:#}"));
                let mut s =
                    Section::new(&format!("{w:?}").to_lowercase(), &format!("{w:?} (failed)"));
                s.text = format!("The experiment failed: {e:#}\n");
                sections.push(s);
            }
            Err(e) => return Err(e),
        }
    }
    if args.which == Which::All {
        let p = crate::report::write_report(&ctx.out_dir, &sections)?;
        println!("report: {}", p.display());
        if !failed.is_empty() {
            anyhow::bail!(
                "{} experiment(s) failed: {}",
                failed.len(),
                failed.join("; ")
            );
        }
    }
    Ok(sections)
}
