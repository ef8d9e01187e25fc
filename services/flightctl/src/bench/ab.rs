//! The A/B rows (`flightctl bench --against DIR`): this build and another build's release
//! binaries (DIR, e.g. an older commit's `target/release`) fly the same two runs, interleaved
//! round by round so that a change in the host's load hits both alike:
//!
//! * the scored in-process harness, `flightctl sim` with a long hover, best of the rounds;
//! * the lockstep full stack with the recorder, `flightctl run` with a 120 s hover, the
//!   median of the rounds (its own `summary.json`: sim time over wall time, start-up and
//!   shutdown included, as the "lockstep full stack" rows).
//!
//! Each build flies its own default configuration (the `config/` it was built beside:
//! `QUAD_CONFIG` is cleared for both), and the harness is timed from outside the process in
//! the same way for both.

use super::table::{row, Row};
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

/// One side of the comparison: its label in the rows and its release folder.
struct Build {
    label: String,
    bins: PathBuf,
}

impl Build {
    fn flightctl(&self) -> Command {
        let mut c = Command::new(self.bins.join("flightctl"));
        c.env_remove("QUAD_CONFIG");
        c
    }

    /// Runs `c` to its end; its stdout, or an error naming the build and its stderr's tail.
    fn output(&self, mut c: Command, what: &str) -> Result<String> {
        let o = c
            .output()
            .with_context(|| format!("{what} of {}", self.label))?;
        if !o.status.success() {
            let err = String::from_utf8_lossy(&o.stderr);
            let tail: Vec<&str> = err.lines().rev().take(5).collect();
            bail!(
                "{what} of {} ended with {}: {}",
                self.label,
                o.status,
                tail.into_iter().rev().collect::<Vec<_>>().join(" / ")
            );
        }
        Ok(String::from_utf8_lossy(&o.stdout).into_owned())
    }
}

/// The sim seconds in `flightctl sim`'s last line, "speed …x real time (S s sim in W s)".
fn sim_seconds(stdout: &str) -> Option<f64> {
    let line = stdout.lines().rev().find(|l| l.starts_with("speed "))?;
    let inner = line.split('(').nth(1)?;
    inner.split(" s sim in ").next()?.trim().parse().ok()
}

/// The two sides, or an error naming the folder that holds no build.
fn builds(other: &Path) -> Result<[Build; 2]> {
    let builds = [
        Build {
            label: "this build".into(),
            bins: crate::launcher::bin_dir(),
        },
        Build {
            label: format!("the build in {}", other.display()),
            bins: other.to_path_buf(),
        },
    ];
    for b in &builds {
        if !b.bins.join("flightctl").is_file() {
            bail!(
                "bench --against: no flightctl in {} (build that tree with `cargo build --release --bins`)",
                b.bins.display()
            );
        }
    }
    Ok(builds)
}

/// Checks that `other` holds a build before anything is measured.
pub(super) fn check(other: &Path) -> Result<()> {
    builds(other).map(|_| ())
}

pub(super) fn rows(other: &Path, scratch: &Path, quick: bool) -> Result<Vec<Row>> {
    let builds = builds(other)?;
    let (rounds, sim_hover, run_hover) = if quick {
        (1, 60.0, 5.0)
    } else {
        (3, 1200.0, 120.0)
    };
    let mut harness: Vec<Vec<(f64, f64)>> = vec![Vec::new(); builds.len()];
    let mut lockstep: Vec<Vec<(f64, f64, f64)>> = vec![Vec::new(); builds.len()];
    let mut revision = vec![String::from("revision unknown"); builds.len()];
    for round in 0..rounds {
        for (i, b) in builds.iter().enumerate() {
            let mut c = b.flightctl();
            c.args(["sim", "--seed", "1", "--duration", &sim_hover.to_string()]);
            let t0 = Instant::now();
            let out = b.output(c, "`flightctl sim`")?;
            let wall = t0.elapsed().as_secs_f64();
            let sim = sim_seconds(&out).with_context(|| {
                format!(
                    "`flightctl sim` of {} printed no \"speed … s sim in\" line",
                    b.label
                )
            })?;
            harness[i].push((sim, wall));

            let dir = scratch.join(format!("ab-{i}-{round}"));
            let pipeline = format!("bench-ab-{}-{i}", std::process::id());
            let mut c = b.flightctl();
            c.args([
                "run",
                "--quiet",
                "--seed",
                "1",
                "--duration",
                &run_hover.to_string(),
                "--pipeline",
                &pipeline,
                "--out",
            ])
            .arg(&dir);
            let ran = b.output(c, "`flightctl run`");
            runtime::sweep_shm(&pipeline);
            ran?;
            let summary = std::fs::read_dir(&dir)?
                .filter_map(|e| e.ok())
                .map(|e| e.path().join("summary.json"))
                .find(|p| p.is_file())
                .with_context(|| format!("no run folder of {} in {}", b.label, dir.display()))?;
            let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&summary)?)?;
            let num = |k: &str| {
                s[k].as_f64()
                    .with_context(|| format!("{}: no number `{k}`", summary.display()))
            };
            lockstep[i].push((num("speed")?, num("sim_s")?, num("wall_s")?));
            if let Some(r) = s["git_revision"].as_str() {
                revision[i] = format!("git {r}");
            }
            let _ = std::fs::remove_dir_all(&dir);
        }
    }
    let mut rows = Vec::new();
    for (i, (b, runs)) in builds.iter().zip(&harness).enumerate() {
        let speeds: Vec<String> = runs.iter().map(|(s, w)| format!("{:.0}", s / w)).collect();
        let (sim, wall) = runs
            .iter()
            .copied()
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .expect("a round");
        rows.push(row(
            &format!(
                "A/B in-process harness (`flightctl sim`), {} ({})",
                b.label, revision[i]
            ),
            format!("{:.0}× real time", sim / wall),
            &format!(
                "{sim:.0} s sim in {wall:.2} s, the process's wall time; best of {} interleaved runs ({}×)",
                runs.len(),
                speeds.join(", ")
            ),
        ));
    }
    for (i, (b, runs)) in builds.iter().zip(&lockstep).enumerate() {
        let mut runs = runs.clone();
        runs.sort_by(|a, b| a.0.total_cmp(&b.0));
        let speeds: Vec<String> = runs.iter().map(|r| format!("{:.1}", r.0)).collect();
        let (speed, sim, wall) = runs[runs.len() / 2];
        rows.push(row(
            &format!(
                "A/B lockstep full stack, recorder on (`flightctl run`), {} ({})",
                b.label, revision[i]
            ),
            format!("{speed:.1}× real time"),
            &format!(
                "{sim:.1} s sim in {wall:.2} s wall (its summary.json); median of {} interleaved runs ({}×)",
                runs.len(),
                speeds.join(", ")
            ),
        ));
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sim_seconds_come_from_the_speed_line() {
        let out = "{\n  \"pwm_clamped\": 0\n}\nspeed 1051x real time (305.5 s sim in 0.29 s)\n";
        assert_eq!(sim_seconds(out), Some(305.5));
        assert_eq!(sim_seconds("no such line\n"), None);
    }
}
