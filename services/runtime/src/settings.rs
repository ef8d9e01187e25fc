//! Settings: every environment variable the runtime reads, declared once in [`ALL`] (name,
//! kind, allowed values, default, what it does) and read only through the accessors here.
//!
//! Values are parsed strictly: an on/off setting takes `on`, `off`, `1` or `0`; a number is a
//! whole number in its range; a word is one of its words (white space around a value is
//! ignored). [`check`] reads them all and names every bad value: [`crate::Runtime::new`] and
//! [`crate::prepare_domain`] call it first, so a process, or a run, with a bad value is refused
//! at start. The accessors that cannot fail in their signature (functions other crates call
//! before a runtime exists) warn once, naming the variable and its allowed values, and use the
//! default.
//!
//! The variables of [`crate::CommonArgs`] are in the table too ([`Kind::Arg`]): clap reads and
//! parses those. `RUST_LOG` is `tracing`'s filter ([`rust_log`]). Variables other crates read
//! (the launcher's `QUAD_PIN`, `QUAD_CONFIG`, the recorder's and the plant's own) are theirs.

use anyhow::{anyhow, bail, Result};
use std::env::VarError;
use std::path::PathBuf;

/// What a setting's variable holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// On or off: `on` / `1`, `off` / `0`; `default` when unset.
    Switch { default: bool },
    /// A whole number in `min..=max`; `default` when unset (`None`: the setting's doc says).
    Int {
        min: i64,
        max: i64,
        default: Option<i64>,
    },
    /// One of `words`; `default` when unset.
    Word {
        words: &'static [&'static str],
        default: &'static str,
    },
    /// A directory, taken as it is; unset or empty: the setting's doc says.
    Dir,
    /// A command-line argument's variable ([`crate::CommonArgs`]), read and parsed by clap;
    /// `default` is the argument's default.
    Arg { default: &'static str },
}

impl Kind {
    const fn switch(default: bool) -> Kind {
        Kind::Switch { default }
    }
    const fn int(min: i64, max: i64, default: Option<i64>) -> Kind {
        Kind::Int { min, max, default }
    }
    const fn word(words: &'static [&'static str], default: &'static str) -> Kind {
        Kind::Word { words, default }
    }
}

/// One environment variable of the runtime.
#[derive(Debug)]
pub struct Setting {
    pub name: &'static str,
    pub kind: Kind,
    /// What it does.
    pub doc: &'static str,
}

const US_MAX: i64 = 1_000_000;

pub const PIPELINE: Setting = Setting {
    name: "QUAD_PIPELINE",
    kind: Kind::Arg { default: "quad" },
    doc: "pipeline name, the iceoryx2 domain (`--pipeline`)",
};
pub const CLOCK: Setting = Setting {
    name: "QUAD_CLOCK",
    kind: Kind::Arg {
        default: "lockstep",
    },
    doc: "clock mode, lockstep or realtime (`--clock`)",
};
pub const INSTANCE: Setting = Setting {
    name: "QUAD_INSTANCE",
    kind: Kind::Arg { default: "0" },
    doc: "instance id of this process, set by the supervisor; 0: from the pid (`--instance`)",
};
pub const IOX_ROOT: Setting = Setting {
    name: "QUAD_IOX_ROOT",
    kind: Kind::Dir,
    doc: "iceoryx2's management root; unset or empty: /dev/shm/quadstack-iceoryx2-<uid>/ (`iox_root`)",
};
pub const LAYOUT_VERSION: Setting = Setting {
    name: "QUAD_LAYOUT_VERSION",
    kind: Kind::int(1, i32::MAX as i64, None),
    doc: "the pipeline's message layout version, set by the supervisor for every process; a process of another build (a Python stage's generated messages among them) refuses to start; unset: not checked (`check_layout_version`)",
};
pub const BELLS: Setting = Setting {
    name: "QUAD_BELLS",
    kind: Kind::switch(true),
    doc: "futex doorbells for the plant and stages; off: they wait in the WaitSet (`bell`)",
};
pub const SPIN_US: Setting = Setting {
    name: "QUAD_SPIN_US",
    kind: Kind::int(0, US_MAX, None),
    doc: "µs the plant and stages poll their inputs before they block; unset: 50 in lockstep (on the stages' shared CPU with doorbells: the hand-over), 0 in real time (`spin_budget_ns`)",
};
pub const SPIN_OBSERVER_US: Setting = Setting {
    name: "QUAD_SPIN_OBSERVER_US",
    kind: Kind::int(0, US_MAX, None),
    doc: "µs the observers poll their inputs before they block; unset: 50 in lockstep, 0 in real time (`spin_budget_ns`)",
};
pub const HANDOVER: Setting = Setting {
    name: "QUAD_HANDOVER",
    kind: Kind::word(&["auto", "sleep", "yield"], "auto"),
    doc: "how the lockstep chain hands a tick on when it shares one CPU; auto: as the plant measures (`handover`)",
};
pub const PIN_STAGES: Setting = Setting {
    name: "QUAD_PIN_STAGES",
    kind: Kind::int(i32::MIN as i64, i32::MAX as i64, None),
    doc: "the CPU the plant and stages share (0–1023 pins; any other number pins nothing, and keeps the chain's real-time placement off); unset: not pinned (`placement`)",
};
pub const PIN_OBSERVERS: Setting = Setting {
    name: "QUAD_PIN_OBSERVERS",
    kind: Kind::int(i32::MIN as i64, i32::MAX as i64, None),
    doc: "the CPU of the monitor, recorder and supervisor, as QUAD_PIN_STAGES (`placement`)",
};
pub const RT_PRIORITY: Setting = Setting {
    name: "QUAD_RT_PRIORITY",
    kind: Kind::int(0, 99, Some(5)),
    doc: "real time: SCHED_FIFO priority of the plant and stages, the monitor one below (at least 1), when the system allows it (root, CAP_SYS_NICE or RLIMIT_RTPRIO); 0: the normal scheduler (`placement`)",
};
pub const RT_PIN: Setting = Setting {
    name: "QUAD_RT_PIN",
    kind: Kind::word(&["chain", "off"], "off"),
    doc: "chain: under SCHED_FIFO, each process of the control chain pins itself to a CPU by its place in the chain (`rt_pin_chain`)",
};
pub const RT_SPIN_US: Setting = Setting {
    name: "QUAD_RT_SPIN_US",
    kind: Kind::int(0, 1000, Some(0)),
    doc: "real time: µs before its next input is due that a stage wakes and polls, and after it that it keeps polling; 0: off (`anticipation_ns`)",
};
pub const DUE_WAIT_US: Setting = Setting {
    name: "QUAD_DUE_WAIT_US",
    kind: Kind::int(0, 1000, Some(200)),
    doc: "real time: µs a stage waits for a secondary input's sample of a tick where one is due; 0: off (`DueWait`)",
};
pub const RT_CPU_LATENCY_US: Setting = Setting {
    name: "QUAD_RT_CPU_LATENCY_US",
    kind: Kind::int(0, i32::MAX as i64, None),
    doc: "real time: the CPU wake-up latency asked of the kernel, µs (/dev/cpu_dma_latency, needs root); unset: none (`CpuLatencyRequest`)",
};

/// Every setting of the runtime.
pub const ALL: &[&Setting] = &[
    &PIPELINE,
    &CLOCK,
    &INSTANCE,
    &IOX_ROOT,
    &LAYOUT_VERSION,
    &BELLS,
    &SPIN_US,
    &SPIN_OBSERVER_US,
    &HANDOVER,
    &PIN_STAGES,
    &PIN_OBSERVERS,
    &RT_PRIORITY,
    &RT_PIN,
    &RT_SPIN_US,
    &DUE_WAIT_US,
    &RT_CPU_LATENCY_US,
];

/// The real-time tuning profile (`flightctl run --realtime --tuned`, the bench's "tuned" rows):
/// each variable is applied only where the environment does not set it already.
/// * `QUAD_RT_SPIN_US=400`: [`crate::anticipation_ns`]; 400 µs because a timed sleep on the
///   reference VM wakes 30–200 µs late (p50–p99, with the CPU latency request; 50–270 µs
///   without): with 100–150 µs one tick in ~50 overran the anticipation and paid a full wake-up
///   (p99 400–1600 µs), with 250 p99 was 210–230 µs, with 400 110–125 µs.
/// * `QUAD_RT_PRIORITY=10`: SCHED_FIFO for the plant and stages ([`crate::placement`]), above
///   the defaults' 5, so that a tuned pipeline keeps its CPUs beside a default one.
/// * `QUAD_RT_CPU_LATENCY_US=0`: [`crate::CpuLatencyRequest`].
/// * `QUAD_RT_PIN=chain`: [`crate::rt_pin_chain`].
pub const RT_TUNED: &[(&str, &str)] = &[
    (RT_SPIN_US.name, "400"),
    (RT_PRIORITY.name, "10"),
    (RT_CPU_LATENCY_US.name, "0"),
    (RT_PIN.name, "chain"),
];

/// Reads every setting: an error naming each bad value (its variable, the value and what is
/// allowed), if any.
pub fn check() -> Result<()> {
    let bad: Vec<String> = ALL
        .iter()
        .filter_map(|s| s.check().err())
        .map(|e| format!("{e:#}"))
        .collect();
    if bad.is_empty() {
        Ok(())
    } else {
        bail!("{}", bad.join("; "))
    }
}

impl Setting {
    /// The variable's value, `None` when unset: the one place the runtime reads its
    /// environment (with [`Setting::is_set`] and [`Setting::dir`]).
    fn raw(&self) -> Result<Option<String>> {
        match std::env::var(self.name) {
            Ok(v) => Ok(Some(v)),
            Err(VarError::NotPresent) => Ok(None),
            Err(VarError::NotUnicode(v)) => Err(self.bad(&v.to_string_lossy())),
        }
    }

    /// Whether the variable is set at all (to any value).
    pub fn is_set(&self) -> bool {
        std::env::var_os(self.name).is_some()
    }

    /// What the variable may hold, for error messages.
    pub fn allowed(&self) -> String {
        match self.kind {
            Kind::Switch { .. } => "on, off, 1 or 0".into(),
            Kind::Int { min, max, .. } => format!("a whole number from {min} to {max}"),
            Kind::Word { words, .. } => match words.split_last() {
                Some((last, [])) => last.to_string(),
                Some((last, rest)) => format!("{} or {last}", rest.join(", ")),
                None => String::new(),
            },
            Kind::Dir => "a directory".into(),
            Kind::Arg { .. } => "what the command line's argument takes".into(),
        }
    }

    fn bad(&self, value: &str) -> anyhow::Error {
        anyhow!("{}=`{value}`: expected {}", self.name, self.allowed())
    }

    fn not_a(&self, what: &str) -> anyhow::Error {
        anyhow!("{} is not {what} setting", self.name)
    }

    /// An on/off setting's value from `raw` (`None`: unset).
    pub fn parse_switch(&self, raw: Option<&str>) -> Result<bool> {
        let Kind::Switch { default } = self.kind else {
            return Err(self.not_a("an on/off"));
        };
        let Some(v) = raw else {
            return Ok(default);
        };
        match v.trim() {
            "on" | "1" => Ok(true),
            "off" | "0" => Ok(false),
            _ => Err(self.bad(v)),
        }
    }

    /// A number setting's value from `raw` (`None`: unset, and no default).
    pub fn parse_int(&self, raw: Option<&str>) -> Result<Option<i64>> {
        let Kind::Int { min, max, default } = self.kind else {
            return Err(self.not_a("a number"));
        };
        let Some(v) = raw else {
            return Ok(default);
        };
        match v.trim().parse::<i64>() {
            Ok(n) if (min..=max).contains(&n) => Ok(Some(n)),
            _ => Err(self.bad(v)),
        }
    }

    /// A word setting's value from `raw` (`None`: unset).
    pub fn parse_word(&self, raw: Option<&str>) -> Result<&'static str> {
        let Kind::Word { words, default } = self.kind else {
            return Err(self.not_a("a word"));
        };
        let Some(v) = raw else {
            return Ok(default);
        };
        words
            .iter()
            .find(|w| **w == v.trim())
            .copied()
            .ok_or_else(|| self.bad(v))
    }

    /// Whether `raw` is a valid value (`None`: unset, always valid). Not checked here: a
    /// directory (any value) and a command-line argument's variable (clap's).
    pub fn check_value(&self, raw: Option<&str>) -> Result<()> {
        match self.kind {
            Kind::Switch { .. } => self.parse_switch(raw).map(drop),
            Kind::Int { .. } => self.parse_int(raw).map(drop),
            Kind::Word { .. } => self.parse_word(raw).map(drop),
            Kind::Dir | Kind::Arg { .. } => Ok(()),
        }
    }

    /// The value from the environment, or an error naming the variable.
    pub fn switch(&self) -> Result<bool> {
        self.parse_switch(self.raw()?.as_deref())
    }
    pub fn int(&self) -> Result<Option<i64>> {
        self.parse_int(self.raw()?.as_deref())
    }
    pub fn word(&self) -> Result<&'static str> {
        self.parse_word(self.raw()?.as_deref())
    }
    /// Whether the environment's value is valid.
    pub fn check(&self) -> Result<()> {
        match self.kind {
            Kind::Dir | Kind::Arg { .. } => Ok(()),
            _ => self.check_value(self.raw()?.as_deref()),
        }
    }

    /// A directory setting's value (unset or empty: `None`). Any value is taken, UTF-8 or not.
    pub fn dir(&self) -> Option<PathBuf> {
        std::env::var_os(self.name)
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
    }

    /// The value from the environment, or on a bad value a warning (once per variable) and
    /// the default.
    pub fn switch_or_default(&self) -> bool {
        self.switch()
            .unwrap_or_else(|e| self.warn(e, || self.parse_switch(None).unwrap_or_default()))
    }
    pub fn int_or_default(&self) -> Option<i64> {
        self.int()
            .unwrap_or_else(|e| self.warn(e, || self.parse_int(None).ok().flatten()))
    }

    fn warn<T>(&self, e: anyhow::Error, default: impl FnOnce() -> T) -> T {
        static WARNED: std::sync::Mutex<Vec<&'static str>> = std::sync::Mutex::new(Vec::new());
        let mut warned = WARNED.lock().unwrap_or_else(|p| p.into_inner());
        if !warned.contains(&self.name) {
            warned.push(self.name);
            tracing::warn!("{e:#}: using the default");
        }
        default()
    }
}

impl Setting {
    /// The value when the variable is unset, as it would be written.
    pub fn default_text(&self) -> String {
        match self.kind {
            Kind::Switch { default } => if default { "on" } else { "off" }.into(),
            Kind::Int {
                default: Some(n), ..
            } => n.to_string(),
            Kind::Int { default: None, .. } => "(none)".into(),
            Kind::Word { default, .. } => default.into(),
            Kind::Dir => "(none)".into(),
            Kind::Arg { default } => default.into(),
        }
    }

    /// The value in effect: the environment's, checked, or the default.
    pub fn resolved(&self) -> Result<String> {
        self.check()?;
        Ok(match self.raw()? {
            Some(v) if !(matches!(self.kind, Kind::Dir) && v.is_empty()) => v.trim().to_string(),
            _ => self.default_text(),
        })
    }

    /// The value the real-time tuning profile ([`RT_TUNED`]) gives it, if any.
    pub fn tuned(&self) -> Option<&'static str> {
        RT_TUNED
            .iter()
            .find(|(n, _)| *n == self.name)
            .map(|(_, v)| *v)
    }
}

/// Every setting with its value in effect, one per line (`flightctl settings`): name, value
/// (`*`: set in the environment), default, the tuned profile's value, what it may hold, doc.
pub fn table() -> String {
    let rows: Vec<[String; 6]> = ALL
        .iter()
        .map(|s| {
            let value = match s.resolved() {
                Ok(v) if s.is_set() => format!("{v} *"),
                Ok(v) => v,
                Err(e) => format!("BAD ({e:#})"),
            };
            [
                s.name.to_string(),
                value,
                s.default_text(),
                s.tuned().unwrap_or("").to_string(),
                s.allowed(),
                s.doc.to_string(),
            ]
        })
        .collect();
    let head = [
        "setting",
        "value",
        "default",
        "tuned",
        "allowed",
        "what it does",
    ]
    .map(String::from);
    let mut width = [0usize; 5];
    for r in std::iter::once(&head).chain(&rows) {
        for (w, c) in width.iter_mut().zip(r) {
            *w = (*w).max(c.chars().count());
        }
    }
    let mut out = String::new();
    for r in std::iter::once(&head).chain(&rows) {
        let mut line = String::new();
        for (i, c) in r.iter().enumerate() {
            if i < 5 {
                line += &format!("{c:<w$}  ", w = width[i]);
            } else {
                line += c;
            }
        }
        out += line.trim_end();
        out.push('\n');
    }
    out += "(* set in the environment; tuned: the values of `flightctl run --realtime --tuned`)\n";
    out
}

// Typed accessors. Those returning a `Result` are strict (their callers report errors); the
// others, read after `check` in a runtime, fall back to the default with a warning elsewhere.

/// `QUAD_IOX_ROOT`, if set and not empty.
pub fn iox_root() -> Option<PathBuf> {
    IOX_ROOT.dir()
}

/// `QUAD_BELLS`.
pub fn bells() -> bool {
    BELLS.switch_or_default()
}

/// `QUAD_SPIN_OBSERVER_US` for an observer, else `QUAD_SPIN_US`, in µs, if set.
pub fn spin_us(observer: bool) -> Option<u64> {
    let s = if observer {
        &SPIN_OBSERVER_US
    } else {
        &SPIN_US
    };
    s.int_or_default().map(|us| us as u64)
}

/// `QUAD_HANDOVER`: `auto`, `sleep` or `yield`.
pub fn handover() -> Result<&'static str> {
    HANDOVER.word()
}

/// `QUAD_PIN_OBSERVERS` for an observer, else `QUAD_PIN_STAGES`, if set.
pub fn pin_cpu(observer: bool) -> Option<i32> {
    let s = if observer {
        &PIN_OBSERVERS
    } else {
        &PIN_STAGES
    };
    s.int_or_default().map(|c| c as i32)
}

/// `QUAD_RT_PRIORITY`, unless 0: the plant's and stages' SCHED_FIFO priority in real time.
pub fn rt_priority() -> Option<i32> {
    RT_PRIORITY
        .int_or_default()
        .filter(|p| *p > 0)
        .map(|p| p as i32)
}

/// `QUAD_RT_PIN=chain`.
pub fn rt_pin_chain() -> Result<bool> {
    Ok(RT_PIN.word()? == "chain")
}

/// `QUAD_RT_SPIN_US`, µs.
pub fn rt_spin_us() -> u64 {
    RT_SPIN_US.int_or_default().unwrap_or(0) as u64
}

/// `QUAD_DUE_WAIT_US`, µs.
pub fn due_wait_us() -> u64 {
    DUE_WAIT_US.int_or_default().unwrap_or(0) as u64
}

/// `QUAD_RT_CPU_LATENCY_US`, µs, if set.
pub fn rt_cpu_latency_us() -> Result<Option<i32>> {
    Ok(RT_CPU_LATENCY_US.int()?.map(|us| us as i32))
}

/// `QUAD_LAYOUT_VERSION`: an error naming both versions when the pipeline's layout version is
/// not this build's.
pub fn check_layout_version() -> Result<()> {
    match LAYOUT_VERSION.int()? {
        Some(v) if v as u64 != ipc_types::LAYOUT_VERSION => anyhow::bail!(
            "this binary's messages are layout version {}, the pipeline's are layout version {v}",
            ipc_types::LAYOUT_VERSION
        ),
        _ => Ok(()),
    }
}

/// `RUST_LOG`, `tracing`'s filter, if set.
pub fn rust_log() -> Option<String> {
    std::env::var("RUST_LOG").ok()
}

#[cfg(test)]
mod tests;
