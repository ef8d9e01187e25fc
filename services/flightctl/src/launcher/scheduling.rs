//! The scheduling of a real-time run's processes: whether the system allows the real-time
//! priority the plant, the stages and the monitor ask for (checked once, and said in one line
//! when it does not), and what the kernel gave each process while it flew (summary.json
//! `scheduling`).

use super::spawn::Proc;
use serde::Serialize;
use std::time::{Duration, Instant};

/// summary.json `scheduling` (real time only).
#[derive(Debug, Clone, Serialize)]
pub struct SchedulingReport {
    /// The SCHED_FIFO priority of the plant and stages (`QUAD_RT_PRIORITY`; the monitor one
    /// below); `None`: 0, the normal scheduler asked for.
    pub priority: Option<i32>,
    /// Whether the system allowed it (root, CAP_SYS_NICE or RLIMIT_RTPRIO); `None`: none asked.
    pub allowed: Option<bool>,
    /// The kernel's refusal, when it did not.
    pub refused: Option<String>,
    /// What each process had in flight (the last of its samples, every 100 ms).
    pub processes: Vec<ProcessScheduling>,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ProcessScheduling {
    /// The stage, `plant`, `recorder`, `monitor` (a thread of flightctl) or `supervisor`.
    pub process: String,
    pub instance: u64,
    /// `SCHED_FIFO`, `SCHED_OTHER`, `SCHED_IDLE`, …
    pub policy: String,
    /// Its real-time priority (0 outside SCHED_FIFO / SCHED_RR).
    pub priority: i32,
}

impl SchedulingReport {
    /// One line for people: the processes grouped by what they got.
    pub fn text(&self) -> String {
        let mut groups: Vec<(String, Vec<&str>)> = Vec::new();
        for p in &self.processes {
            let key = match p.priority {
                0 => p.policy.clone(),
                n => format!("{} {n}", p.policy),
            };
            match groups.iter_mut().find(|(k, _)| *k == key) {
                Some((_, names)) => names.push(&p.process),
                None => groups.push((key, vec![&p.process])),
            }
        }
        let got: Vec<String> = groups
            .iter()
            .map(|(k, names)| format!("{k}: {}", names.join(", ")))
            .collect();
        match (self.priority, self.allowed) {
            (Some(prio), Some(false)) => format!(
                "SCHED_FIFO {prio} not allowed, normal scheduler; {}",
                got.join("; ")
            ),
            _ => got.join("; "),
        }
    }
}

/// Watches the scheduling of a real-time pipeline's processes.
pub(super) struct Scheduling {
    report: SchedulingReport,
    sampled: Option<Instant>,
}

impl Scheduling {
    const EVERY: Duration = Duration::from_millis(100);

    /// Real time only: checks whether the priority asked for is allowed, and when it is not,
    /// says so in one line (the processes find the same and run on the normal scheduler).
    pub fn check(clock: runtime::Clock) -> Option<Scheduling> {
        if clock != runtime::Clock::Realtime {
            return None;
        }
        let priority = runtime::settings::rt_priority();
        let refused = priority.and_then(|p| runtime::may_take_rt_priority(p).err());
        if let (Some(prio), Some(e)) = (priority, &refused) {
            tracing::warn!(
                "real time without SCHED_FIFO: priority {prio} is not allowed here ({e}; it needs \
                 root, CAP_SYS_NICE or RLIMIT_RTPRIO of {prio} or more): the plant, the stages \
                 and the monitor run on the normal scheduler, where the machine's other work \
                 delays them: commands may come late or be missed and the monitor may miss \
                 samples (summary.json: scheduling)"
            );
        }
        Some(Scheduling {
            report: SchedulingReport {
                priority,
                allowed: priority.map(|_| refused.is_none()),
                refused: refused.map(|e| e.to_string()),
                processes: Vec::new(),
            },
            sampled: None,
        })
    }

    /// While the plant flies (`flying`), every 100 ms: what the kernel gives each running
    /// process of `procs`, the monitor thread `monitor_tid` and this (the supervisor's) thread.
    pub fn sample(&mut self, procs: &mut [Proc], monitor_tid: i32, flying: bool) {
        if !flying || self.sampled.is_some_and(|t| t.elapsed() < Self::EVERY) {
            return;
        }
        self.sampled = Some(Instant::now());
        let mut seen: Vec<(String, u64, i32)> = procs
            .iter_mut()
            .filter(|p| p.shadow_for.is_none() && !p.restarted)
            .filter_map(|p| {
                p.poll()
                    .is_none()
                    .then(|| (p.name.clone(), p.instance, p.child.id() as i32))
            })
            .collect();
        if monitor_tid > 0 {
            seen.push(("monitor".into(), 0, monitor_tid));
        }
        seen.push(("supervisor".into(), 0, runtime::thread_id()));
        for (process, instance, tid) in seen {
            let Some((policy, priority)) = runtime::scheduling_of(tid) else {
                continue;
            };
            let got = ProcessScheduling {
                process,
                instance,
                policy: runtime::policy_name(policy).to_string(),
                priority,
            };
            let list = &mut self.report.processes;
            match list
                .iter_mut()
                .find(|p| p.process == got.process && p.instance == got.instance)
            {
                Some(p) => *p = got,
                None => list.push(got),
            }
        }
    }

    pub fn report(self) -> SchedulingReport {
        self.report
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn got(process: &str, policy: &str, priority: i32) -> ProcessScheduling {
        ProcessScheduling {
            process: process.into(),
            instance: 0,
            policy: policy.into(),
            priority,
        }
    }

    #[test]
    fn the_line_groups_the_processes_by_what_they_got() {
        let mut r = SchedulingReport {
            priority: Some(5),
            allowed: Some(true),
            refused: None,
            processes: vec![
                got("plant", "SCHED_FIFO", 5),
                got("mixer", "SCHED_FIFO", 5),
                got("monitor", "SCHED_FIFO", 4),
                got("recorder", "SCHED_IDLE", 0),
            ],
        };
        assert_eq!(
            r.text(),
            "SCHED_FIFO 5: plant, mixer; SCHED_FIFO 4: monitor; SCHED_IDLE: recorder"
        );
        r.allowed = Some(false);
        r.processes = vec![
            got("plant", "SCHED_OTHER", 0),
            got("monitor", "SCHED_OTHER", 0),
        ];
        assert_eq!(
            r.text(),
            "SCHED_FIFO 5 not allowed, normal scheduler; SCHED_OTHER: plant, monitor"
        );
    }
}
