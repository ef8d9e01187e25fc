//! `flightctl`: launch and inspect the flight stack.

use anyhow::Result;
use clap::{Parser, Subcommand};
use flightctl::launcher::{self, RunOptions};
use flightctl::RunSpec;
use plant::{PlantOptions, Rig};
use quad_config::StackConfig;
use runtime::Clock;
use std::path::PathBuf;

#[derive(Debug, Parser)]
#[command(
    name = "flightctl",
    about = "Launch, fly and inspect the quadrotor flight stack",
    version
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Debug, clap::Args, Clone)]
struct MissionArgs {
    /// Hover time before landing, s.
    #[arg(long, default_value_t = 30.0)]
    duration: f64,
    /// Seed of the plant's noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Plant truth profile: `course`, `mismatch`, `indoor`, `gusty`, `family:N` (vehicle N of
    /// the family) or a TOML file (never read by the stack).
    #[arg(long, default_value = "course")]
    vehicle: String,
    /// Turn every noise source off.
    #[arg(long)]
    no_noise: bool,
    /// Folder with the stack's vehicle.toml and gains.toml.
    #[arg(long, env = "QUAD_CONFIG")]
    config: Option<PathBuf>,
    /// A gains overlay: its keys over gains.toml (before any --set), e.g.
    /// `--gains config/writeup-default.toml` (the write-up's default parameters).
    #[arg(long, value_name = "FILE")]
    gains: Option<PathBuf>,
    /// Override a configuration value, e.g. `--set attitude_estimator.rho=0.02`.
    #[arg(long = "set")]
    sets: Vec<String>,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Fly the default mission in the multi-process pipeline and write a run folder.
    Run {
        #[command(flatten)]
        mission: MissionArgs,
        /// Where the run folder goes.
        #[arg(long, default_value = "recordings")]
        out: PathBuf,
        /// Pipeline name (the iceoryx2 domain).
        #[arg(long, env = "QUAD_PIPELINE", default_value = "quad")]
        pipeline: String,
        /// Pace by the wall clock instead of lockstep. The plant and stages run under SCHED_FIFO
        /// priority 5 and the monitor 4 (QUAD_RT_PRIORITY) when the system allows it (root,
        /// CAP_SYS_NICE or RLIMIT_RTPRIO); a warning says when not.
        #[arg(long)]
        realtime: bool,
        /// With --realtime: the low-latency profile (stages anticipate their inputs, SCHED_FIFO
        /// 10, idle CPUs poll, the chain dealt over the CPUs; root for the polling).
        /// Sets QUAD_RT_SPIN_US=400, QUAD_RT_PRIORITY=10, QUAD_RT_CPU_LATENCY_US=0 and
        /// QUAD_RT_PIN=chain where they are not set. Costs CPU.
        #[arg(long, requires = "realtime")]
        tuned: bool,
        /// Print less.
        #[arg(long)]
        quiet: bool,
        /// Do not record MCAP and Rerun files.
        #[arg(long)]
        no_record: bool,
        /// Also stream live to a Rerun viewer: a gRPC URL (rerun+http://HOST:9876/proxy), or
        /// `spawn` to start one (needs `rerun` on PATH).
        #[arg(long, num_args = 0..=1, default_missing_value = "spawn")]
        viewer: Option<String>,
        /// Pin every process of the pipeline to this CPU (faster lockstep on few cores).
        #[arg(long)]
        pin_cpu: Option<usize>,
        /// Fly this mission file's waypoints after the take-off instead of the hover, then
        /// land (e.g. config/square.toml); `--duration` then caps the run (it ends at most 60 s
        /// after it).
        #[arg(long = "mission", value_name = "FILE", conflicts_with = "commanded")]
        mission_file: Option<PathBuf>,
        /// Calibrate, then wait on the ground for commands (`flightctl cmd`); the run ends after
        /// the landing, on `flightctl stop`, or 60 s after `--duration`.
        #[arg(long)]
        commanded: bool,
        /// Also run the MAVLink bridge to a ground station at `udpout:HOST:PORT` (QGroundControl
        /// listens on udpout:127.0.0.1:14550).
        #[arg(long, value_name = "URL")]
        mavlink: Option<String>,
        /// With --mavlink: the address the bridge binds (default: the loopback address).
        #[arg(long, requires = "mavlink")]
        mavlink_bind: Option<String>,
        /// With --mavlink: take commands from any sender, not only the ground station.
        #[arg(long, requires = "mavlink")]
        mavlink_accept_any_sender: bool,
        /// Run a stage from a Python file instead of its Rust binary, e.g.
        /// `--stage-python attitude=examples/python/attitude.py` (with the project's venv:
        /// `QUAD_PY`, else `QUAD_VENV`, else target/py-venv; `scripts/setup-python.sh` makes it).
        #[arg(long = "stage-python", value_name = "STAGE=FILE")]
        stage_python: Vec<String>,
        /// With --mavlink: MAVLink 2 signing with this key file (64 hex digits); unsigned or
        /// wrongly signed frames are then refused and counted.
        #[arg(long, requires = "mavlink", value_name = "FILE")]
        mavlink_signing_key: Option<PathBuf>,
    },
    /// Command a running pipeline's vehicle; prints the commander's answer (exit status 1 if
    /// it refused).
    Cmd {
        #[command(subcommand)]
        what: flightctl::cmd::CmdWhat,
        #[arg(long, global = true, env = "QUAD_PIPELINE", default_value = "quad")]
        pipeline: String,
        /// Seconds to wait for the answer.
        #[arg(long, global = true, default_value_t = 5.0)]
        timeout: f64,
    },
    /// Replay a recorded run: re-publish it over iceoryx2, or with --stage re-run one stage on
    /// its recorded inputs and compare with its recorded outputs (first divergence reported).
    Replay {
        mcap: PathBuf,
        /// Re-run this stage (sensors, attitude, heightflow, controller, mixer) instead.
        #[arg(long)]
        stage: Option<String>,
        /// Override a configuration value of the recorded config (with --stage).
        #[arg(long = "set")]
        sets: Vec<String>,
        /// Publish at recorded speed instead of as fast as possible.
        #[arg(long)]
        realtime: bool,
        /// Pipeline to publish into.
        #[arg(long, env = "QUAD_PIPELINE", default_value = "quad")]
        pipeline: String,
    },
    /// Convert a recording: `convert RUN.mcap --to rrd` regenerates the Rerun file.
    Convert {
        mcap: PathBuf,
        #[arg(long, default_value = "rrd")]
        to: String,
        #[arg(short, long)]
        output: Option<PathBuf>,
    },
    /// The messages' schemas for other languages: `--python` the ctypes module
    /// (python/quadstack/messages.py is its output), `--layout` the Rust layout as JSON.
    Schema {
        #[arg(long, conflicts_with = "layout", required_unless_present = "layout")]
        python: bool,
        #[arg(long)]
        layout: bool,
        /// Write here instead of standard output.
        #[arg(short, long)]
        output: Option<PathBuf>,
    },
    /// The MAVLink parameters (gains.toml's numbers): id, key, value, the stages a set swaps.
    Params {
        #[arg(long, env = "QUAD_CONFIG")]
        config: Option<PathBuf>,
        /// Override a configuration value first.
        #[arg(long = "set")]
        sets: Vec<String>,
    },
    /// Every QUAD_ setting of the runtime with its value in effect here, its default, the
    /// tuned profile's value, what it may hold and what it does.
    Settings,
    /// A running pipeline's topics: `list` (type, rate, writer, readers, live ports), `hz TOPIC`,
    /// `echo TOPIC [--field F]` (decoded by the recording's schema).
    Topic(flightctl::topic::TopicArgs),
    /// Status of every process of a running pipeline (pid, instance, binary, last tick, health).
    Status {
        #[arg(long, env = "QUAD_PIPELINE", default_value = "quad")]
        pipeline: String,
        /// Print the raw JSON.
        #[arg(long)]
        json: bool,
    },
    /// Restart one stage of a running pipeline; it resumes from its last outputs.
    Restart {
        stage: String,
        #[arg(long, env = "QUAD_PIPELINE", default_value = "quad")]
        pipeline: String,
    },
    /// Hot-swap one stage of a running pipeline: a new instance (another binary and/or new
    /// parameters) starts beside the old one, takes its state from the old one's last output,
    /// runs in shadow until in step, and takes over at a defined tick.
    Swap {
        stage: String,
        /// The new binary (default: the one the stage runs now).
        #[arg(long, conflicts_with = "python")]
        bin: Option<PathBuf>,
        /// A Python stage file instead (e.g. examples/python/attitude.py), run with the
        /// supervisor's venv Python (as `run --stage-python`).
        #[arg(long)]
        python: Option<PathBuf>,
        /// Configuration overrides for the new instance, e.g. `attitude_estimator.rho=0.02`.
        #[arg(long = "set")]
        sets: Vec<String>,
        #[arg(long, env = "QUAD_PIPELINE", default_value = "quad")]
        pipeline: String,
        /// Give up waiting for the hand-over after this many seconds.
        #[arg(long, default_value_t = 30.0)]
        timeout: f64,
    },
    /// Stop a running pipeline cleanly.
    Stop {
        #[arg(long, env = "QUAD_PIPELINE", default_value = "quad")]
        pipeline: String,
    },
    /// Measure plant and stack cost, harness and lockstep speed; print a table.
    Bench {
        /// Shorter runs (for smoke tests).
        #[arg(long)]
        quick: bool,
        /// Also write the table to this file (e.g. BENCHMARKS.md).
        #[arg(long)]
        write: Option<PathBuf>,
        #[arg(long, env = "QUAD_CONFIG")]
        config: Option<PathBuf>,
        /// Measure memory over a 10-minute real-time run (default: the ~20 s latency run).
        #[arg(long)]
        long: bool,
        /// Only the rows of one section (`python`: the Python stage beside the Rust one).
        #[arg(long, value_parser = ["python"])]
        only: Option<String>,
        /// A/B: this build's in-process rows, then this build and the one in DIR (another
        /// tree's `target/release`) flying the scored harness and the lockstep full stack with
        /// the recorder, interleaved in the same run.
        #[arg(long, value_name = "DIR", conflicts_with_all = ["only", "long"])]
        against: Option<PathBuf>,
    },
    /// The echo side of the bench's raw iceoryx2 ping-pong (internal).
    #[command(hide = true)]
    BenchPeer {
        #[arg(long)]
        pipeline: String,
        /// Busy-poll instead of waking through an event in a WaitSet.
        #[arg(long)]
        poll: bool,
        /// Wake through the runtime's futex doorbells, on CPU 0.
        #[arg(long, conflicts_with = "poll")]
        bell: bool,
    },
    /// Run the write-up's experiments (imu, identify, attitude, control, heightflow, hover,
    /// all): prints the numbers, writes figures and reports/REPORT.md. `experiment --help`.
    #[command(disable_help_flag = true)]
    Experiment {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// Print vehicle N of the Crazyflie-class family (`--vehicle family:N`) as a truth profile
    /// (TOML), or write it to a file.
    Family {
        /// The vehicle's index.
        index: u64,
        /// Write the profile here instead of printing it.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Fly the same mission in the in-process harness (same stage code, one process).
    Sim {
        #[command(flatten)]
        mission: MissionArgs,
        /// Write the truth stream here (raw Truth messages).
        #[arg(long)]
        truth_out: Option<PathBuf>,
    },
}

fn main() {
    runtime::init_logging();
    let cli = Cli::parse();
    if let Err(e) = run(cli) {
        eprintln!("flightctl: error: {e:#}");
        std::process::exit(1);
    }
}

fn config_dir(m: &MissionArgs) -> PathBuf {
    m.config.clone().unwrap_or_else(StackConfig::default_dir)
}

/// The mission's overrides: those of its `--gains` file, then its `--set`s.
fn mission_sets(m: &MissionArgs) -> Result<Vec<String>> {
    let mut sets = match &m.gains {
        Some(f) => StackConfig::load_dir(&config_dir(m))?.gains_file_overrides(f)?,
        None => Vec::new(),
    };
    sets.extend(m.sets.iter().cloned());
    Ok(sets)
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Run {
            mission,
            out,
            pipeline,
            realtime,
            tuned,
            quiet,
            no_record,
            viewer,
            pin_cpu,
            mission_file,
            commanded,
            mavlink,
            mavlink_bind,
            mavlink_accept_any_sender,
            mavlink_signing_key,
            stage_python,
        } => {
            let mut mission = mission;
            mission.sets = mission_sets(&mission)?;
            if let Some(f) = &mission_file {
                mission.sets.extend(
                    quad_config::MissionFile::load(f, quad_config::MAX_MISSION_WAYPOINTS)?
                        .overrides(),
                );
            }
            if commanded {
                mission.sets.push("mission.start=\"commanded\"".into());
            }
            if tuned {
                // the processes of the pipeline inherit it
                for (k, v) in runtime::RT_TUNED {
                    if std::env::var_os(k).is_none() {
                        std::env::set_var(k, v);
                    }
                }
            }
            let opts = RunOptions {
                pipeline,
                clock: if realtime {
                    Clock::Realtime
                } else {
                    Clock::Lockstep
                },
                seed: mission.seed,
                vehicle: mission.vehicle.clone(),
                noise: !mission.no_noise,
                duration: mission.duration,
                out,
                config_dir: config_dir(&mission),
                sets: mission.sets.clone(),
                bin_dir: launcher::bin_dir(),
                quiet,
                record: !no_record,
                viewer,
                pin_cpu,
                python_stages: stage_python
                    .iter()
                    .map(|a| {
                        let (st, file) = a.split_once('=').ok_or_else(|| {
                            anyhow::anyhow!("--stage-python {a}: expected STAGE=FILE")
                        })?;
                        let st = ipc_types::Stage::from_name(st).ok_or_else(|| {
                            anyhow::anyhow!("--stage-python: unknown stage `{st}`")
                        })?;
                        Ok((st, PathBuf::from(file)))
                    })
                    .collect::<Result<Vec<_>>>()?,
                mavlink: mavlink.map(|url| launcher::MavlinkOptions {
                    url,
                    bind: mavlink_bind,
                    accept_any_sender: mavlink_accept_any_sender,
                    signing_key: mavlink_signing_key,
                }),
            };
            let (dir, summary) = launcher::run(&opts)?;
            launcher::print_summary(&dir, &summary);
            Ok(())
        }
        Cmd::Replay {
            mcap,
            stage,
            sets,
            realtime,
            pipeline,
        } => {
            if let Some(st) = stage {
                let stage = ipc_types::Stage::from_name(&st)
                    .ok_or_else(|| anyhow::anyhow!("unknown stage `{st}`"))?;
                let r = flightctl::replay::replay_stage(&mcap, stage, &sets)?;
                match r.divergence {
                    None => {
                        println!(
                            "{}: {} outputs re-computed, bit-identical to the recording",
                            st, r.compared
                        );
                        Ok(())
                    }
                    Some(d) => {
                        println!(
                            "{}: first divergence after {} identical outputs: {d}",
                            st,
                            r.compared - 1
                        );
                        std::process::exit(2);
                    }
                }
            } else {
                let args = runtime::CommonArgs {
                    pipeline,
                    clock: Clock::Lockstep,
                    instance: 0,
                };
                let n = flightctl::replay::republish(&mcap, &args, realtime)?;
                println!("replayed {n} messages");
                Ok(())
            }
        }
        Cmd::Experiment { args } => {
            let bin = launcher::bin_dir().join("experiment");
            let st = std::process::Command::new(&bin)
                .args(&args)
                .status()
                .map_err(|e| anyhow::anyhow!("cannot run {}: {e}", bin.display()))?;
            if !st.success() {
                std::process::exit(st.code().unwrap_or(1));
            }
            Ok(())
        }
        Cmd::Convert { mcap, to, output } => {
            let rec = launcher::bin_dir().join("recorder");
            let mut cmd = std::process::Command::new(&rec);
            cmd.arg("convert").arg(&mcap).arg("--to").arg(&to);
            if let Some(o) = output {
                cmd.arg("--output").arg(o);
            }
            let st = cmd
                .status()
                .map_err(|e| anyhow::anyhow!("cannot run {}: {e}", rec.display()))?;
            if !st.success() {
                std::process::exit(st.code().unwrap_or(1));
            }
            Ok(())
        }
        Cmd::Schema {
            python,
            layout: _,
            output,
        } => {
            let text = if python {
                ipc_types::python::module()
            } else {
                ipc_types::python::layout_json()
            };
            match output {
                Some(p) => std::fs::write(&p, text)
                    .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", p.display()))?,
                None => print!("{text}"),
            }
            Ok(())
        }
        Cmd::Topic(args) => flightctl::topic::run(&args),
        Cmd::Params { config, sets } => {
            let dir = config.unwrap_or_else(StackConfig::default_dir);
            let cfg = StackConfig::load_dir(&dir)?.with_overrides(&sets)?;
            let p = quad_mavlink::params::Params::of(&cfg.gains)?;
            print!("{}", p.table());
            Ok(())
        }
        Cmd::Settings => {
            print!("{}", runtime::settings::table());
            Ok(())
        }
        Cmd::Status { pipeline, json } => {
            let r = runtime::control::request(
                &pipeline,
                ipc_types::ControlRequest {
                    command: ipc_types::control::STATUS,
                    stage: 0,
                    ..Default::default()
                },
                std::time::Duration::from_secs(3),
            )?;
            let text = r.text();
            if json {
                println!("{text}");
            } else {
                let v: serde_json::Value = serde_json::from_str(&text)?;
                println!("pipeline {pipeline} at tick {}", v["tick"]);
                let cell = |v: &serde_json::Value| match v {
                    serde_json::Value::String(s) => s.clone(),
                    serde_json::Value::Null => "-".into(),
                    other => other.to_string(),
                };
                let mut rows = vec![[
                    "stage",
                    "pid",
                    "instance",
                    "last tick",
                    "restarts",
                    "health",
                ]
                .map(String::from)];
                for p in v["processes"].as_array().into_iter().flatten() {
                    rows.push(
                        [
                            "stage",
                            "pid",
                            "instance",
                            "last_tick",
                            "restarts",
                            "health",
                        ]
                        .map(|k| cell(&p[k])),
                    );
                }
                print!("{}", flightctl::columns::render(&rows, &[1, 2, 3, 4]));
                for w in v["swaps"].as_array().into_iter().flatten() {
                    let sets: Vec<&str> = w["sets"]
                        .as_array()
                        .into_iter()
                        .flatten()
                        .filter_map(|s| s.as_str())
                        .collect();
                    println!(
                        "swapped {} at tick {} (pid {} -> {}){}",
                        w["stage"].as_str().unwrap_or("?"),
                        w["tick"],
                        w["old_pid"],
                        w["new_pid"],
                        if sets.is_empty() {
                            String::new()
                        } else {
                            format!(" with {}", sets.join(" "))
                        }
                    );
                }
            }
            Ok(())
        }
        Cmd::Restart { stage, pipeline } => {
            let st = ipc_types::Stage::from_name(&stage)
                .ok_or_else(|| anyhow::anyhow!("unknown stage `{stage}`"))?;
            let r = runtime::control::request(
                &pipeline,
                ipc_types::ControlRequest {
                    command: ipc_types::control::RESTART,
                    stage: st as u64,
                    ..Default::default()
                },
                std::time::Duration::from_secs(3),
            )?;
            println!("{}", r.text());
            if r.ok == 0 {
                std::process::exit(1);
            }
            Ok(())
        }
        Cmd::Swap {
            stage,
            bin,
            python,
            sets,
            pipeline,
            timeout,
        } => swap(&stage, bin, python, sets, &pipeline, timeout),
        Cmd::Cmd {
            what,
            pipeline,
            timeout,
        } => {
            let a = flightctl::command::send(
                &pipeline,
                &what.text()?,
                std::time::Duration::from_secs_f64(timeout),
            )?;
            println!("{}", flightctl::command::describe(&a));
            if a.accepted == 0 {
                std::process::exit(1);
            }
            Ok(())
        }
        Cmd::Stop { pipeline } => {
            let r = runtime::control::request(
                &pipeline,
                ipc_types::ControlRequest {
                    command: ipc_types::control::STOP,
                    stage: 0,
                    ..Default::default()
                },
                std::time::Duration::from_secs(3),
            )?;
            println!("{}", r.text());
            Ok(())
        }
        Cmd::Bench {
            quick,
            write,
            config,
            long,
            only,
            against,
        } => {
            let dir = config.unwrap_or_else(StackConfig::default_dir);
            match (only.as_deref(), against) {
                (_, Some(other)) => {
                    flightctl::bench::run_against(&dir, &other, quick, write.as_deref())?
                }
                (Some("python"), None) => {
                    flightctl::bench::run_python(&dir, quick, write.as_deref())?
                }
                _ => flightctl::bench::run(&dir, quick, long, write.as_deref())?,
            };
            Ok(())
        }
        Cmd::BenchPeer {
            pipeline,
            poll,
            bell,
        } => {
            use flightctl::bench::pingpong::Mode;
            let mode = match (poll, bell) {
                (true, _) => Mode::Poll,
                (_, true) => Mode::Bell,
                _ => Mode::Event,
            };
            flightctl::bench::pingpong::pong(&pipeline, mode)
        }
        Cmd::Family { index, out } => {
            let text = plant::family::profile_text(index)
                .map_err(|e| anyhow::anyhow!("family:{index}: {e}"))?;
            plant::family::profile(index)?;
            match out {
                Some(p) => std::fs::write(&p, text)
                    .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", p.display()))?,
                None => print!("{text}"),
            }
            Ok(())
        }
        Cmd::Sim { mission, truth_out } => {
            let mut sets = mission_sets(&mission)?;
            sets.push(format!("mission.hover_s={}", mission.duration));
            let config = StackConfig::load_dir(&config_dir(&mission))?.with_overrides(&sets)?;
            let spec = RunSpec {
                profile: flightctl::load_profile(&mission.vehicle)?,
                options: PlantOptions {
                    seed: mission.seed,
                    noise: !mission.no_noise,
                    rig: Rig::Free,
                },
                config,
                max_ticks: ((mission.duration + 60.0) / ipc_types::TICK_S) as u64,
            };
            // the truth streams to its file as the run flies (no trace is kept)
            let mut truth_file = match &truth_out {
                Some(p) => Some(std::io::BufWriter::new(
                    std::fs::File::create(p)
                        .map_err(|e| anyhow::anyhow!("cannot create {}: {e}", p.display()))?,
                )),
                None => None,
            };
            let mut write_err = None;
            let t0 = std::time::Instant::now();
            let m = flightctl::harness::fly_scored(&spec, |f, _| {
                if let Some(w) = truth_file.as_mut() {
                    use std::io::Write;
                    if let Err(e) = w.write_all(&flightctl::trace::truth_record(&f.truth)) {
                        write_err.get_or_insert(e);
                    }
                }
            });
            let wall = t0.elapsed().as_secs_f64();
            if let Some(mut w) = truth_file {
                use std::io::Write;
                w.flush()?;
            }
            if let (Some(e), Some(p)) = (write_err, &truth_out) {
                anyhow::bail!("cannot write {}: {e}", p.display());
            }
            println!("{}", serde_json::to_string_pretty(&m)?);
            println!(
                "speed {:.0}x real time ({:.1} s sim in {:.2} s)",
                m.sim_time_s / wall,
                m.sim_time_s,
                wall
            );
            Ok(())
        }
    }
}

/// Asks the supervisor for a swap, then follows its status until the hand-over (or failure).
fn swap(
    stage: &str,
    bin: Option<PathBuf>,
    python: Option<PathBuf>,
    sets: Vec<String>,
    pipeline: &str,
    timeout: f64,
) -> Result<()> {
    let st = ipc_types::Stage::from_name(stage)
        .ok_or_else(|| anyhow::anyhow!("unknown stage `{stage}`"))?;
    let full = |p: Option<PathBuf>, what: &str| -> Result<Option<String>> {
        p.map(|b| {
            std::fs::canonicalize(&b)
                .map(|p| p.display().to_string())
                .map_err(|e| anyhow::anyhow!("--{what} {}: {e}", b.display()))
        })
        .transpose()
    };
    let rec = flightctl::swap_request::swap(
        pipeline,
        st,
        &launcher::SwapArgs {
            bin: full(bin, "bin")?,
            sets,
            python: full(python, "python")?,
        },
        std::time::Duration::from_secs_f64(timeout),
    )?;
    println!(
        "{} swapped at tick {} in {:.1} ms (pid {} -> {}, {}; shadow: {})",
        rec.stage,
        rec.tick,
        rec.request_to_handover_ms,
        rec.old_pid,
        rec.new_pid,
        rec.binary,
        rec.shadow
    );
    Ok(())
}
