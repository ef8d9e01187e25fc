//! The sweeps on a real Ray cluster: a head started on 127.0.0.1 (its own ports and temp
//! folder, stopped after), `experiment hover`, `robustness` and `fleet` (`--quick`) with `--ray`
//! give the JSON of the same sweeps on this machine's cores; a task's worker killed mid-sweep is
//! retried and the sweep completes with the same results; no cluster, or a node without the
//! binary, is a clear error that writes no report.

use integration_tests::*;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// A Ray head on 127.0.0.1 for one test binary; `ray stop` when dropped.
struct Cluster {
    ray: PathBuf,
    temp: PathBuf,
    address: String,
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

impl Cluster {
    fn start() -> Cluster {
        let ray = python().parent().unwrap().join("ray");
        // a short path: Ray's socket paths must stay within the 107 bytes of a unix socket
        let temp = PathBuf::from(format!("/tmp/qray-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&temp);
        std::fs::create_dir_all(&temp).unwrap();
        // Ray's token authentication: a token of this cluster's, which every command of the
        // test (ray start and stop, the sweeps' drivers) finds through RAY_AUTH_TOKEN_PATH
        let token = temp.join("auth_token");
        let random: String = (0..4)
            .map(|_| format!("{:016x}", rand::random::<u64>()))
            .collect();
        std::fs::write(&token, random).unwrap();
        std::env::set_var("RAY_AUTH_TOKEN_PATH", &token);
        let port = free_port();
        let out = Command::new(&ray)
            .args(["start", "--head", "--node-ip-address=127.0.0.1"])
            .arg(format!("--port={port}"))
            .arg(format!("--temp-dir={}", temp.display()))
            .args([
                "--num-cpus=2",
                "--include-dashboard=false",
                "--disable-usage-stats",
                "--object-store-memory=100000000",
            ])
            .arg(format!("--node-manager-port={}", free_port()))
            .arg(format!("--object-manager-port={}", free_port()))
            .env("RAY_USAGE_STATS_ENABLED", "0")
            .output()
            .expect("ray start");
        if !out.status.success() {
            let _ = std::fs::remove_dir_all(&temp);
        }
        assert!(
            out.status.success(),
            "ray start failed:\n{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        Cluster {
            ray,
            temp,
            address: format!("127.0.0.1:{port}"),
        }
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new(&self.ray)
            .args(["stop", "--force"])
            .env("RAY_TMPDIR", &self.temp)
            .output();
        let _ = std::fs::remove_dir_all(&self.temp);
    }
}

/// `experiment WHICH --quick` (and `extra`), its output folder's `WHICH.json` and its stderr.
fn experiment(which: &str, tag: &str, extra: &[&str]) -> (Option<String>, String, bool) {
    let out = scratch(tag);
    let _ = std::fs::remove_dir_all(&out);
    let mut cmd = Command::new(bin_dir().join("experiment"));
    cmd.args([which, "--quick", "--out", out.to_str().unwrap()])
        .args(extra)
        .env("QUAD_CONFIG", repo_root().join("config"))
        .env("QUAD_PY", python())
        .env("RAY_USAGE_STATS_ENABLED", "0");
    let o = output_within(&mut cmd, Duration::from_secs(600), None);
    let json = std::fs::read_to_string(out.join(format!("{which}.json"))).ok();
    (
        json,
        String::from_utf8_lossy(&o.stderr).into_owned(),
        o.status.success(),
    )
}

/// The sweep's report section without its wall time ("the whole run took N s of wall time":
/// the one thing a cluster changes).
fn results(json: &str) -> serde_json::Value {
    let mut v: serde_json::Value = serde_json::from_str(json).unwrap();
    fn strip(v: &mut serde_json::Value) {
        match v {
            serde_json::Value::String(s) => {
                if let (Some(a), Some(b)) = (s.find("took "), s.find(" s of wall time")) {
                    if a < b {
                        s.replace_range(a + 5..b, "N");
                    }
                }
            }
            serde_json::Value::Object(m) => m.values_mut().for_each(strip),
            serde_json::Value::Array(a) => a.iter_mut().for_each(strip),
            _ => {}
        }
    }
    strip(&mut v);
    v
}

static ONE: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn sweeps_on_a_ray_cluster_equal_the_local_ones_and_survive_a_dead_worker() {
    let _one = ONE.lock().unwrap_or_else(|e| e.into_inner());
    let cluster = Cluster::start();
    for which in ["hover", "robustness", "fleet"] {
        let t0 = Instant::now();
        let (local, err, ok) = experiment(which, &format!("ray-{which}-local"), &[]);
        let t_local = t0.elapsed().as_secs_f64();
        assert!(ok, "{which} locally: {err}");
        let t0 = Instant::now();
        let (remote, err, ok) = experiment(
            which,
            &format!("ray-{which}-ray"),
            &["--ray", &cluster.address],
        );
        let t_ray = t0.elapsed().as_secs_f64();
        assert!(ok, "{which} on Ray: {err}");
        let flights: u64 = err
            .lines()
            .filter(|l| l.ends_with(" retried"))
            .filter_map(|l| {
                l.split(" flights in ")
                    .next()?
                    .rsplit(": ")
                    .next()?
                    .parse::<u64>()
                    .ok()
            })
            .sum();
        assert!(flights > 0, "{which}: {err}");
        assert_eq!(
            results(&local.expect("local json")),
            results(&remote.expect("ray json")),
            "{which}: the sweep on Ray differs from the local one"
        );
        eprintln!(
            "{which} --quick: equal on Ray and locally; {flights} flights on Ray, wall {t_local:.1} s locally, {t_ray:.1} s on Ray ({:+.0} ms a flight)",
            (t_ray - t_local) * 1e3 / flights as f64
        );
    }

    // a task's worker killed mid-sweep (the Ray worker whose chunk is flying: the parent of a
    // `shard` process): retried, the same results
    let (local, _, _) = experiment("hover", "ray-kill-local", &[]);
    let killer = std::thread::spawn(|| {
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(120) {
            let ps = Command::new("pgrep")
                .args(["-f", "experiment shard --jobs"])
                .output()
                .unwrap();
            let pids = String::from_utf8_lossy(&ps.stdout).into_owned();
            let parent = pids.split_whitespace().find_map(|pid| {
                let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
                // pid (comm) state ppid ...
                stat.rsplit(") ")
                    .next()?
                    .split_whitespace()
                    .nth(1)?
                    .parse::<i32>()
                    .ok()
            });
            if let Some(worker) = parent {
                unsafe { libc::kill(worker, libc::SIGKILL) };
                return true;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        false
    });
    let (remote, err, ok) = experiment("hover", "ray-kill-ray", &["--ray", &cluster.address]);
    assert!(killer.join().unwrap(), "found a worker to kill");
    assert!(ok, "hover on Ray with a worker killed: {err}");
    let retried = err
        .lines()
        .filter(|l| l.ends_with(" retried"))
        .filter_map(|l| {
            l.split(" retried")
                .next()?
                .rsplit(", ")
                .next()?
                .parse::<u64>()
                .ok()
        })
        .sum::<u64>();
    assert!(retried >= 1, "the retry is counted: {err}");
    assert_eq!(results(&local.unwrap()), results(&remote.unwrap()));

    // a node without the binary: an error naming it
    let jobs = scratch("ray-nobinary").join("jobs.json");
    std::fs::create_dir_all(jobs.parent().unwrap()).unwrap();
    std::fs::write(&jobs, "[{}]").unwrap();
    let missing = Path::new("/nonexistent/experiment");
    let o = Command::new(python())
        .arg(repo_root().join("python/quadstack/ray_sweep.py"))
        .args(["--address", &cluster.address, "--binary"])
        .arg(missing)
        .arg("--jobs")
        .arg(&jobs)
        .arg("--out")
        .arg(jobs.with_extension("out.json"))
        .env("RAY_USAGE_STATS_ENABLED", "0")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{text}");
    assert!(
        text.contains("no binary at /nonexistent/experiment"),
        "{text}"
    );
    drop(cluster);

    // no cluster there: a clear error, and no report
    let (json, err, ok) = experiment(
        "hover",
        "ray-nocluster",
        &["--ray", &format!("127.0.0.1:{}", free_port())],
    );
    assert!(!ok, "{err}");
    assert!(err.contains("no Ray cluster at 127.0.0.1:"), "{err}");
    assert!(json.is_none(), "no report written");
    // and --ray on an experiment that flies no sweep is refused
    let (_, err, ok) = experiment("imu", "ray-imu", &["--ray", "127.0.0.1:1"]);
    assert!(!ok && err.contains("flies no sweep"), "{err}");
}
