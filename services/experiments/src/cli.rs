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
    /// Plant truth profile to run against (`course`, `mismatch`, `indoor`, `gusty`, `family:N`
    /// or a TOML file).
    #[arg(long, global = true, default_value = "course")]
    pub vehicle: String,
    /// Folder with the stack's vehicle.toml and gains.toml.
    #[arg(long, global = true, env = "QUAD_CONFIG")]
    pub config: Option<PathBuf>,
    /// A gains overlay over gains.toml, e.g. `config/writeup-tuned.toml` (the write-up's final
    /// values).
    #[arg(long, global = true, value_name = "FILE")]
    pub gains: Option<PathBuf>,
    /// Shorter runs, fewer seeds.
    #[arg(long, global = true)]
    pub quick: bool,
    #[arg(long, global = true, default_value_t = 1)]
    pub seed: u64,
    /// `identify`: write the identified values into `<config>/vehicle.toml` (otherwise into
    /// `<out>/vehicle.toml`).
    #[arg(long, global = true)]
    pub write_config: bool,
    /// Fly the sweeps' flights (hover, robustness, fleet, and those of `all`) on the Ray
    /// cluster at this address (`ray start --head` prints it; `auto`: the cluster this machine
    /// is part of) instead of this machine's cores; the results are the same.
    #[arg(long, global = true, value_name = "ADDRESS")]
    pub ray: Option<String>,
}

#[derive(Debug, Clone, clap::Subcommand, PartialEq, Eq)]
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
    /// Beyond the write-up: a mission of waypoints (config/square.toml) flown by the
    /// commander: the true path against the waypoints.
    Mission,
    /// Beyond the write-up: endurance over a grid of (mass error, κ error, wind, CoM offset),
    /// a heat map and the envelope in which the stack holds.
    Robustness,
    /// Beyond the write-up: every vehicle of the Crazyflie-class family (`family:N`), its
    /// config identified from its scale and ruler values, then hovered over seeds in its own
    /// world; endurance, distance, take-off drift and identification errors over the fleet.
    Fleet,
    /// Every phase on the plant asked for, on `writeup` and on `indoor`, the mission, the
    /// robustness grid and the fleet, then reports/REPORT.md.
    All,
    /// Print the hash of the reports' inputs (the code and config that decide their numbers);
    /// REPORT.md carries the one it was measured with.
    Inputs,
    /// Fly a list of a sweep's flights (JSON, as a sweep on `--ray` sends them to each node)
    /// on this machine's cores and print their outcomes as JSON, in the same order.
    Shard {
        /// The jobs' file (`-`: standard input).
        #[arg(long)]
        jobs: PathBuf,
    },
}

impl Which {
    /// Whether it flies sweeps (and so may fly them on Ray).
    fn sweeps(&self) -> bool {
        matches!(
            self,
            Which::Hover | Which::Robustness | Which::Fleet | Which::All
        )
    }
}

/// The plants `experiment all` runs every phase on: the one asked for, then `writeup` (the
/// write-up's simulator) and `indoor` (the report keeps a table for each).
fn plants_of_all(asked: &str) -> Vec<String> {
    let mut v = vec![asked.to_string()];
    for p in ["writeup", "indoor"] {
        if asked != p {
            v.push(p.into());
        }
    }
    v
}

pub fn run(args: &ExperimentArgs) -> Result<Vec<Section>> {
    let ctx = Ctx {
        out_dir: args.out.clone(),
        vehicle: args.vehicle.clone(),
        config_dir: args
            .config
            .clone()
            .unwrap_or_else(quad_config::StackConfig::default_dir),
        gains: args.gains.clone(),
        quick: args.quick,
        seed: args.seed,
        backend: match &args.ray {
            None => crate::shard::Backend::Local,
            Some(a) if !args.which.sweeps() => anyhow::bail!(
                "--ray {a}: `{:?}` flies no sweep (--ray serves hover, robustness, fleet and all)",
                args.which
            ),
            Some(a) => crate::shard::Backend::Ray { address: a.clone() },
        },
    };
    if let Which::Shard { jobs } = &args.which {
        crate::shard::serve(jobs)?;
        return Ok(vec![]);
    }
    if args.which == Which::Inputs {
        println!("{}", crate::inputs::hash(&crate::inputs::repo_root())?);
        return Ok(vec![]);
    }
    // measured with the code as it is now
    let inputs = crate::inputs::hash(&crate::inputs::repo_root())
        .unwrap_or_else(|e| format!("unknown ({e:#})"));
    std::fs::create_dir_all(&ctx.out_dir)?;
    if args.which != Which::All {
        let s = one(&args.which, &ctx, args)?;
        s.print();
        crate::report::write_section(&ctx.out_dir, &s)?;
        return Ok(vec![s]);
    }
    let phases = [
        Which::Imu,
        Which::Identify,
        Which::Attitude,
        Which::Control,
        Which::Heightflow,
        Which::Hover,
    ];
    let mut groups = Vec::new();
    let mut failed: Vec<String> = Vec::new();
    let mut all = Vec::new();
    for (i, plant) in plants_of_all(&args.vehicle).iter().enumerate() {
        // the first plant's sections and figures in --out, the next ones in --out/<plant>/
        let dir = if i == 0 {
            PathBuf::new()
        } else {
            PathBuf::from(plant)
        };
        let c = Ctx {
            out_dir: ctx.out_dir.join(&dir),
            vehicle: plant.clone(),
            ..ctx.clone()
        };
        let mut sections = Vec::new();
        let list: &[Which] = if i == 0 {
            &[
                Which::Imu,
                Which::Identify,
                Which::Attitude,
                Which::Control,
                Which::Heightflow,
                Which::Hover,
                Which::Mission,
                Which::Robustness,
                Which::Fleet,
            ]
        } else {
            &phases
        };
        for w in list {
            match one(w, &c, args) {
                Ok(s) => {
                    s.print();
                    crate::report::write_section(&c.out_dir, &s)?;
                    sections.push(s);
                }
                Err(e) => {
                    eprintln!("experiment {w:?} on `{plant}`: error: {e:#}");
                    failed.push(format!("{w:?} on `{plant}`: {e:#}"));
                    let mut s =
                        Section::new(&format!("{w:?}").to_lowercase(), &format!("{w:?} (failed)"));
                    s.text = format!("The experiment failed: {e:#}\n");
                    sections.push(s);
                }
            }
        }
        all.extend(sections.iter().cloned());
        groups.push(crate::report::Group {
            label: format!("plant `{plant}`"),
            dir,
            sections,
        });
    }
    let p = crate::report::write_report(&ctx.out_dir, &groups, &inputs)?;
    println!("report: {}", p.display());
    if !failed.is_empty() {
        anyhow::bail!(
            "{} experiment(s) failed: {}",
            failed.len(),
            failed.join("; ")
        );
    }
    Ok(all)
}

/// One experiment on `ctx`'s plant. Identification writes the config only when asked and only
/// on the plant asked for (never on the second plant of `all`).
fn one(w: &Which, ctx: &Ctx, args: &ExperimentArgs) -> Result<Section> {
    match w {
        Which::Imu => crate::imu::run(ctx),
        Which::Identify => crate::identify::run_with(
            ctx,
            &crate::identify::Options {
                write_config: args.write_config && ctx.vehicle == args.vehicle,
            },
        ),
        Which::Attitude => crate::attitude::run(ctx),
        Which::Control => crate::control::run(ctx),
        Which::Heightflow => crate::heightflow::run(ctx),
        Which::Hover => crate::hover::run(ctx),
        Which::Mission => crate::mission::run(ctx),
        Which::Robustness => crate::robustness::run(ctx),
        Which::Fleet => crate::fleet::run(ctx),
        Which::All | Which::Inputs | Which::Shard { .. } => unreachable!("{w:?} is run by `run`"),
    }
}
