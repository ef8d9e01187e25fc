//! Sweeps as shards. A sweep (the hover endurance over seeds, the robustness grid, the fleet's
//! hovers) is a list of independent flights, each a [`Job`] described by data alone: the plant's
//! truth profile, the stack's configuration, the height/flow stage's rotation compensation, the
//! seed and the hover time. The same code flies a job wherever it runs and returns its
//! [`Endurance`]; a sweep's result is the outcomes in its jobs' order.
//!
//! [`Backend::Local`] flies the jobs on this machine's cores. [`Backend::Ray`] sends them to a
//! Ray cluster (`python/quadstack/ray_sweep.py`: a task a chunk of jobs, each running this
//! binary's `shard --jobs FILE` on its node) and reads the outcomes back. Jobs and outcomes
//! cross as JSON with exact floating point (serde_json's `float_roundtrip`), so a sweep on a
//! cluster equals the local one bit for bit.

use crate::hover::{self, Endurance, Variant};
use anyhow::{bail, Context, Result};
use heightflow::Compensation;
use plant::Profile;
use quad_config::StackConfig;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::Mutex;

/// One flight of a sweep.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Job {
    /// The world: the plant's truth profile (never read by the stack).
    pub profile: Profile,
    /// What the stack flies on.
    pub config: StackConfig,
    /// The height/flow stage's rotation compensation: `none`, `gyro` or `attitude`.
    pub compensation: String,
    pub seed: u64,
    /// Hover time, s.
    pub run_s: f64,
}

impl Job {
    pub fn new(profile: &Profile, v: &Variant, seed: u64, run_s: f64) -> Job {
        Job {
            profile: profile.clone(),
            config: v.config.clone(),
            compensation: compensation_name(v.compensation).into(),
            seed,
            run_s,
        }
    }

    /// Flies the job.
    pub fn fly(&self) -> Result<Endurance> {
        let v = Variant {
            name: String::new(),
            config: self.config.clone(),
            compensation: compensation_of(&self.compensation)?,
        };
        Ok(hover::endurance(
            &self.profile,
            &v,
            self.seed,
            self.run_s,
            None,
        ))
    }
}

fn compensation_name(c: Compensation) -> &'static str {
    match c {
        Compensation::None => "none",
        Compensation::Gyro => "gyro",
        Compensation::Attitude => "attitude",
    }
}

fn compensation_of(s: &str) -> Result<Compensation> {
    Ok(match s {
        "none" => Compensation::None,
        "gyro" => Compensation::Gyro,
        "attitude" => Compensation::Attitude,
        _ => bail!("unknown compensation `{s}` (none, gyro or attitude)"),
    })
}

/// Where a sweep's jobs fly.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub enum Backend {
    /// On this machine's cores.
    #[default]
    Local,
    /// On the Ray cluster at this address (`ray start --head` prints it; `auto`: the cluster
    /// this machine belongs to).
    Ray { address: String },
}

/// Flies `jobs` on `backend`; the outcomes in the jobs' order. `label` names the progress bar.
pub fn run(jobs: &[Job], backend: &Backend, label: &str, bar: bool) -> Result<Vec<Endurance>> {
    match backend {
        Backend::Local => local(jobs, label, bar),
        Backend::Ray { address } => on_ray(jobs, address, label),
    }
}

/// Flies `jobs` on every core of this machine.
pub fn local(jobs: &[Job], label: &str, bar: bool) -> Result<Vec<Endurance>> {
    crate::parallel(jobs, label, bar, Job::fly)
        .into_iter()
        .collect()
}

/// `shard --jobs FILE` (`-`: standard input): flies the jobs of a JSON list on this machine's
/// cores and prints their outcomes, a JSON list in the same order, on standard output.
pub fn serve(jobs: &Path) -> Result<()> {
    let text = if jobs == Path::new("-") {
        std::io::read_to_string(std::io::stdin()).context("reading the jobs from stdin")?
    } else {
        std::fs::read_to_string(jobs).with_context(|| format!("reading {}", jobs.display()))?
    };
    let jobs: Vec<Job> = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a list of jobs", jobs.display()))?;
    let out = local(&jobs, "shard", false)?;
    println!("{}", serde_json::to_string(&out)?);
    Ok(())
}

/// The Ray driver of this process: python/quadstack/ray_sweep.py serving sweeps over its
/// standard input and output, connected to one cluster for every sweep of the run (a driver's
/// start-up and connection cost seconds; an experiment flies dozens of sweeps).
struct Driver {
    address: String,
    child: std::process::Child,
    to: std::process::ChildStdin,
    from: std::io::BufReader<std::process::ChildStdout>,
}

static DRIVER: Mutex<Option<Driver>> = Mutex::new(None);

impl Driver {
    fn start(address: &str) -> Result<Driver> {
        use std::process::{Command, Stdio};
        // the project's venv, as the launcher finds it for Python stages
        let py = flightctl::launcher::python::interpreter()?;
        let script = crate::inputs::repo_root().join("python/quadstack/ray_sweep.py");
        let me = std::env::current_exe().context("this binary's path")?;
        let mut child = Command::new(&py)
            .arg(&script)
            .args(["--address", address])
            .arg("--binary")
            .arg(&me)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .with_context(|| format!("running {} {}", py.display(), script.display()))?;
        let to = child.stdin.take().expect("piped");
        let mut from = std::io::BufReader::new(child.stdout.take().expect("piped"));
        let line = answer(&mut from)?;
        if !line.is_some_and(|l| l.contains("\"ready\"")) {
            let st = child.wait()?;
            bail!("no sweep on Ray at {address}: its driver ended ({st}; its error is above)");
        }
        Ok(Driver {
            address: address.into(),
            child,
            to,
            from,
        })
    }
}

/// The driver's next answer (the text after its mark; the other lines it prints are Ray's and
/// go to stderr); `None` when it ended.
fn answer(from: &mut impl std::io::BufRead) -> std::io::Result<Option<String>> {
    const MARK: &str = "@ray_sweep ";
    loop {
        let mut line = String::new();
        if from.read_line(&mut line)? == 0 {
            return Ok(None);
        }
        match line.strip_prefix(MARK) {
            Some(a) => return Ok(Some(a.to_string())),
            None => eprint!("{line}"),
        }
    }
}

/// Sends `jobs` to the Ray cluster at `address` through this process's driver.
fn on_ray(jobs: &[Job], address: &str, label: &str) -> Result<Vec<Endurance>> {
    use std::io::Write;
    let mut d = DRIVER.lock().expect("driver");
    if d.as_ref().is_none_or(|d| d.address != address) {
        *d = Some(Driver::start(address)?);
    }
    let drv = d.as_mut().expect("started");
    let req = serde_json::json!({ "label": label, "jobs": jobs });
    let answered = writeln!(drv.to, "{req}")
        .and_then(|_| drv.to.flush())
        .and_then(|_| answer(&mut drv.from));
    let Ok(Some(line)) = answered else {
        let st = drv.child.wait();
        *d = None;
        bail!(
            "the sweep on Ray at {address} failed: its driver ended ({st:?}; its error is above)"
        );
    };
    if line.trim_start().starts_with('{') {
        let v: serde_json::Value = serde_json::from_str(&line)?;
        bail!(
            "the sweep on Ray at {address} failed: {}",
            v["error"].as_str().unwrap_or(&line)
        );
    }
    let out: Vec<Endurance> = serde_json::from_str(&line).context("the Ray driver's outcomes")?;
    if out.len() != jobs.len() {
        bail!(
            "Ray returned {} outcomes for {} jobs",
            out.len(),
            jobs.len()
        );
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_job_crosses_json_exactly_and_flies_the_same() {
        let profile = Profile::named("indoor").unwrap();
        let base = StackConfig::defaults();
        let job = Job::new(&profile, &hover::ours(&base), 3, 2.0);
        let text = serde_json::to_string(&job).unwrap();
        let back: Job = serde_json::from_str(&text).unwrap();
        assert_eq!(serde_json::to_string(&back).unwrap(), text);
        assert_eq!(back.config, job.config);
        let (a, b) = (job.fly().unwrap(), back.fly().unwrap());
        assert_eq!(
            serde_json::to_string(&a).unwrap(),
            serde_json::to_string(&b).unwrap()
        );
        // and an outcome crosses back exactly
        let o: Endurance = serde_json::from_str(&serde_json::to_string(&a).unwrap()).unwrap();
        assert_eq!(o.max_dist.to_bits(), a.max_dist.to_bits());
        let mut bad = job.clone();
        bad.compensation = "sideways".into();
        assert!(format!("{:#}", bad.fly().unwrap_err()).contains("unknown compensation"));
    }
}
