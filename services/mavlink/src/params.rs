//! The parameter protocol's view of gains.toml: every number (and each element of a list of
//! numbers) of the sections a stage flies on is one parameter, with a MAVLink id of at most 16
//! characters made from its section and key (`hover.tau_velocity` → `HOV_TAU_VELOCITY`,
//! `attitude_control.tau_rate[1]` → `ATC_TAU_RATE_1`). A parameter set is the configuration
//! override of its key (`--set section.key=value`), carried out by hot-swapping the stages that
//! own the section. Text settings, lists of lists and the `[mavlink]` section are not
//! parameters; one parameter is the bridge's own ([`TAKEOFF_ALT`]).

use anyhow::{anyhow, bail, Result};
use ipc_types::Stage;

/// The sections that are parameters: (section, id prefix, the stages that read it).
pub const SECTIONS: &[(&str, &str, &[Stage])] = &[
    ("calibration", "CAL", &[Stage::Sensors]),
    ("attitude_estimator", "ATE", &[Stage::Attitude]),
    ("height_flow", "HF", &[Stage::Heightflow]),
    ("attitude_control", "ATC", &[Stage::Controller]),
    ("hover", "HOV", &[Stage::Controller]),
    ("mission", "MIS", &[Stage::Controller]),
    ("mixer", "MIX", &[Stage::Mixer]),
    ("battery", "BAT", &[Stage::Controller, Stage::Mixer]),
    ("commander", "CMD", &[Stage::Controller]),
];

/// gains.toml sections that are no parameter (no stage reads them).
pub const NOT_PARAMETERS: &[&str] = &["mavlink"];

/// The bridge's own parameter (PX4's name, which MAVSDK's `set_takeoff_altitude` sets): the
/// height of a take-off that gives none, m. It starts at `mission.takeoff_height`, and a set
/// takes effect in the bridge at once (no stage reads it).
pub const TAKEOFF_ALT: &str = "MIS_TAKEOFF_ALT";

/// MAVLink's longest parameter id.
pub const MAX_ID: usize = 16;

/// What kind of number a parameter is (all go on the wire as REAL32).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Kind {
    Float,
    Int,
    Bool,
}

#[derive(Debug, Clone)]
pub struct Param {
    pub id: String,
    pub section: &'static str,
    pub key: String,
    /// The element, for a list of numbers.
    pub index: Option<usize>,
    pub kind: Kind,
    pub value: f64,
    pub owners: &'static [Stage],
}

impl Param {
    /// `section.key` or `section.key[i]`.
    pub fn name(&self) -> String {
        match self.index {
            Some(i) => format!("{}.{}[{i}]", self.section, self.key),
            None => format!("{}.{}", self.section, self.key),
        }
    }
}

/// The parameters of one configuration, section by section ([`SECTIONS`]), keys sorted.
#[derive(Debug, Clone)]
pub struct Params {
    pub list: Vec<Param>,
}

impl Params {
    pub fn of(gains: &quad_config::Gains) -> Result<Params> {
        let table = toml::Value::try_from(gains)?;
        let table = table
            .as_table()
            .ok_or_else(|| anyhow!("gains: not a table"))?;
        let mut list = Vec::new();
        for (section, prefix, owners) in SECTIONS {
            let Some(keys) = table.get(*section).and_then(|v| v.as_table()) else {
                bail!("gains.toml has no section [{section}]");
            };
            for (key, v) in keys {
                let mut push = |index: Option<usize>, v: &toml::Value| {
                    let (kind, value) = match v {
                        toml::Value::Float(x) => (Kind::Float, *x),
                        toml::Value::Integer(i) => (Kind::Int, *i as f64),
                        toml::Value::Boolean(b) => (Kind::Bool, *b as u8 as f64),
                        _ => return,
                    };
                    let mut words: Vec<String> =
                        key.split('_').map(|w| w.to_ascii_uppercase()).collect();
                    words.insert(0, prefix.to_string());
                    if let Some(i) = index {
                        words.push(i.to_string());
                    }
                    list.push(Param {
                        id: short_id(words),
                        section,
                        key: key.clone(),
                        index,
                        kind,
                        value,
                        owners,
                    });
                };
                match v {
                    toml::Value::Array(a) => {
                        for (i, x) in a.iter().enumerate() {
                            push(Some(i), x);
                        }
                    }
                    other => push(None, other),
                }
            }
        }
        list.push(Param {
            id: TAKEOFF_ALT.into(),
            section: "mavlink",
            key: "takeoff_alt".into(),
            index: None,
            kind: Kind::Float,
            value: gains.mission.takeoff_height,
            owners: &[],
        });
        Ok(Params { list })
    }

    pub fn find(&self, id: &str) -> Option<usize> {
        self.list.iter().position(|p| p.id == id)
    }

    /// The configuration override that sets parameter `i` to `value`, or why the value cannot
    /// be one of it (an integer or a flag that is not). Range checks are the configuration's.
    pub fn override_for(&self, i: usize, value: f64) -> Result<String> {
        let p = &self.list[i];
        if !value.is_finite() {
            bail!("{} must be a finite number", p.id);
        }
        let text = |kind: Kind, v: f64| -> Result<String> {
            Ok(match kind {
                Kind::Float => format!("{v:?}"),
                Kind::Int if v.fract() == 0.0 && v.abs() < 2f64.powi(53) => format!("{}", v as i64),
                Kind::Int => bail!("{} takes a whole number, not {v}", p.id),
                Kind::Bool if v == 0.0 || v == 1.0 => (v == 1.0).to_string(),
                Kind::Bool => bail!("{} takes 0 or 1, not {v}", p.id),
            })
        };
        let rhs = match p.index {
            None => text(p.kind, value)?,
            Some(idx) => {
                // the whole list, with this element replaced
                let items: Result<Vec<String>> = self
                    .list
                    .iter()
                    .filter(|q| q.section == p.section && q.key == p.key)
                    .map(|q| text(q.kind, if q.index == Some(idx) { value } else { q.value }))
                    .collect();
                format!("[{}]", items?.join(", "))
            }
        };
        Ok(format!("{}.{}={rhs}", p.section, p.key))
    }
}

impl Params {
    /// `flightctl params`: index, id, key, value and owners, one parameter a row.
    pub fn table(&self) -> String {
        let mut rows = vec![["index", "id", "key", "value", "swaps"].map(String::from)];
        for (i, p) in self.list.iter().enumerate() {
            let owners: Vec<&str> = p.owners.iter().map(|s| s.name()).collect();
            rows.push([
                i.to_string(),
                p.id.clone(),
                p.name(),
                match p.kind {
                    Kind::Float => format!("{}", wire(p.value)),
                    Kind::Int => format!("{}", p.value as i64),
                    Kind::Bool => format!("{} ({})", p.value, p.value != 0.0),
                },
                owners.join(" "),
            ]);
        }
        format!(
            "{}{} parameters\n",
            quad_client::columns::render(&rows, &[0]),
            self.list.len()
        )
    }
}

/// An id of at most [`MAX_ID`] characters from its words: joined by `_`, the longest word
/// (the first of equals) shortened by a letter until it fits.
fn short_id(mut words: Vec<String>) -> String {
    let len = |w: &[String]| w.iter().map(String::len).sum::<usize>() + w.len() - 1;
    while len(&words) > MAX_ID {
        // the prefix (first) and an index (last, digits) stay whole
        let Some((i, _)) = words
            .iter()
            .enumerate()
            .skip(1)
            .filter(|(_, w)| w.len() > 1 && !w.chars().all(|c| c.is_ascii_digit()))
            .rev()
            .max_by_key(|(_, w)| w.len())
        else {
            break;
        };
        words[i].pop();
    }
    words.join("_")
}

/// A value as it goes on the wire and comes back (REAL32): what a ground station shows.
pub fn wire(v: f64) -> f32 {
    v as f32
}

/// A REAL32 from the wire as the decimal number it was typed as (`0.8f32` is 0.8, not
/// 0.800000011920929).
pub fn from_wire(v: f32) -> f64 {
    format!("{v}").parse().unwrap_or(v as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> Params {
        let cfg =
            quad_config::StackConfig::load_dir(&quad_config::StackConfig::default_dir()).unwrap();
        Params::of(&cfg.gains).unwrap()
    }

    #[test]
    fn every_section_is_a_parameter_section_or_declared_not_one() {
        let cfg =
            quad_config::StackConfig::load_dir(&quad_config::StackConfig::default_dir()).unwrap();
        let t = toml::Value::try_from(&cfg.gains).unwrap();
        for section in t.as_table().unwrap().keys() {
            assert!(
                SECTIONS.iter().any(|s| s.0 == section) || NOT_PARAMETERS.contains(&&**section),
                "gains section [{section}] is neither a parameter section nor declared not one"
            );
        }
    }

    #[test]
    fn ids_are_unique_short_and_readable() {
        let p = params();
        assert!(p.list.len() > 50, "{}", p.list.len());
        let mut seen = std::collections::HashSet::new();
        for q in &p.list {
            assert!(q.id.len() <= MAX_ID && q.id.is_ascii(), "{}", q.id);
            assert!(seen.insert(q.id.clone()), "{} twice", q.id);
        }
        let id = |name: &str| p.list.iter().find(|q| q.name() == name).unwrap().id.clone();
        assert_eq!(id("hover.tau_velocity"), "HOV_TAU_VELOCITY");
        assert_eq!(id("attitude_control.tau_rate[1]"), "ATC_TAU_RATE_1");
        assert_eq!(id("attitude_estimator.rho"), "ATE_RHO");
        // text settings and lists of lists are not parameters
        assert!(p
            .list
            .iter()
            .all(|q| q.key != "mode" && q.key != "waypoints"));
    }

    #[test]
    fn a_set_is_the_override_of_its_key_and_loads() {
        let p = params();
        let cfg =
            quad_config::StackConfig::load_dir(&quad_config::StackConfig::default_dir()).unwrap();
        let i = p.find("HOV_TAU_VELOCITY").unwrap();
        let o = p.override_for(i, from_wire(0.8)).unwrap();
        assert_eq!(o, "hover.tau_velocity=0.8");
        assert_eq!(
            cfg.clone()
                .with_overrides(&[o])
                .unwrap()
                .gains
                .hover
                .tau_velocity,
            0.8
        );
        let i = p.find("ATC_TAU_RATE_1").unwrap();
        assert_eq!(
            p.override_for(i, 0.04).unwrap(),
            "attitude_control.tau_rate=[0.035, 0.04, 0.15]"
        );
        let i = p.find("CAL_WINDOW").unwrap();
        assert_eq!(p.override_for(i, 400.0).unwrap(), "calibration.window=400");
        assert!(p.override_for(i, 400.5).is_err());
        let i = p.find("BAT_COMPENSATION").unwrap();
        assert_eq!(
            p.override_for(i, 0.0).unwrap(),
            "battery.compensation=false"
        );
        assert!(p.override_for(i, 2.0).is_err());
        assert!(p.override_for(i, f64::NAN).is_err());
        // a value the configuration refuses is refused there, with the key named
        let i = p.find("HOV_TAU_VELOCITY").unwrap();
        let e = cfg
            .with_overrides(&[p.override_for(i, -1.0).unwrap()])
            .map(|_| ())
            .unwrap_err();
        assert!(format!("{e:#}").contains("tau_velocity"), "{e:#}");
    }
}
