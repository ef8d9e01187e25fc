//! The settings table and its parsing. (This file names variables only through the table, so
//! that the source scan below holds for it too.)

use super::*;
use std::path::Path;

/// Values a setting must take, and values it must refuse, by its kind.
fn good_and_bad(s: &Setting) -> (Vec<String>, Vec<String>) {
    let strs = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    match s.kind {
        Kind::Switch { .. } => (
            strs(&["on", "off", "1", "0", " on", "off\n"]),
            strs(&["", "yes", "no", "true", "ON", "Off", "2", "-1", "o n"]),
        ),
        Kind::Int { min, max, default } => {
            let mut good = vec![min.to_string(), max.to_string(), format!(" {min} ")];
            good.extend(default.map(|d| d.to_string()));
            let mut bad = strs(&["", " ", "x", "1.5", "1e3", "0x10", "12 us"]);
            bad.extend(min.checked_sub(1).map(|n| n.to_string()));
            bad.extend(max.checked_add(1).map(|n| n.to_string()));
            (good, bad)
        }
        Kind::Word { words, .. } => {
            let mut bad = strs(&["", "bogus", "on", "1"]);
            bad.push(words[0].to_uppercase());
            bad.push(format!("{}x", words[0]));
            (strs(words), bad)
        }
        // any value: taken as it is, or (the command line's) parsed by clap
        Kind::Dir | Kind::Arg { .. } => (strs(&["", "x", "/tmp/x/"]), vec![]),
    }
}

#[test]
fn every_setting_takes_its_good_values_and_names_its_bad_ones() {
    for s in ALL {
        s.check_value(None)
            .unwrap_or_else(|e| panic!("{}: unset must be valid: {e:#}", s.name));
        let (good, bad) = good_and_bad(s);
        for v in &good {
            s.check_value(Some(v))
                .unwrap_or_else(|e| panic!("{}=`{v}` must be taken: {e:#}", s.name));
        }
        for v in &bad {
            let e = match s.check_value(Some(v)) {
                Ok(()) => panic!("{}=`{v}` must be refused", s.name),
                Err(e) => format!("{e:#}"),
            };
            let named = format!("{}=`{v}`", s.name);
            assert!(
                e.contains(&named) && e.contains(&s.allowed()),
                "{named}: the error must name the variable, the value and the allowed ones: {e}"
            );
        }
    }
}

#[test]
fn values_mean_what_the_table_says() {
    // on/off: one spelling each, plus 1/0; unset: the default
    for (v, on) in [("on", true), ("1", true), ("off", false), ("0", false)] {
        assert_eq!(BELLS.parse_switch(Some(v)).unwrap(), on, "{v}");
    }
    assert!(BELLS.parse_switch(None).unwrap());
    // numbers: in range, white space around them ignored; unset: the default or none
    assert_eq!(RT_CPU_LATENCY_US.parse_int(Some(" 20 ")).unwrap(), Some(20));
    assert_eq!(RT_CPU_LATENCY_US.parse_int(None).unwrap(), None);
    assert_eq!(SPIN_US.parse_int(None).unwrap(), None);
    assert_eq!(DUE_WAIT_US.parse_int(None).unwrap(), Some(200));
    assert_eq!(RT_SPIN_US.parse_int(None).unwrap(), Some(0));
    assert_eq!(RT_PRIORITY.parse_int(None).unwrap(), Some(5));
    assert_eq!(PIN_STAGES.parse_int(Some("-1")).unwrap(), Some(-1));
    // words
    assert_eq!(HANDOVER.parse_word(None).unwrap(), "auto");
    assert_eq!(HANDOVER.parse_word(Some("yield")).unwrap(), "yield");
    assert_eq!(RT_PIN.parse_word(None).unwrap(), "off");
    assert_eq!(RT_PIN.parse_word(Some("chain")).unwrap(), "chain");
    // a reader of another kind is an error, not a guess
    assert!(BELLS.parse_int(Some("1")).is_err());
    assert!(SPIN_US.parse_switch(Some("1")).is_err());
    assert!(RT_PIN.parse_switch(None).is_err());
}

/// The launcher's checks before a run starts print these (tests/tests/badinput.rs).
#[test]
fn errors_name_the_variable_the_value_and_the_choices() {
    let e = |s: &Setting, v: &str| format!("{:#}", s.parse_word(Some(v)).unwrap_err());
    assert_eq!(
        e(&RT_PIN, "spread"),
        format!("{}=`spread`: expected chain or off", RT_PIN.name)
    );
    assert_eq!(
        e(&HANDOVER, "spin"),
        format!("{}=`spin`: expected auto, sleep or yield", HANDOVER.name)
    );
    let e = format!("{:#}", RT_SPIN_US.parse_int(Some("2000")).unwrap_err());
    assert_eq!(
        e,
        format!(
            "{}=`2000`: expected a whole number from 0 to 1000",
            RT_SPIN_US.name
        )
    );
    let e = format!("{:#}", BELLS.parse_switch(Some("yes")).unwrap_err());
    assert_eq!(e, format!("{}=`yes`: expected on, off, 1 or 0", BELLS.name));
}

#[test]
fn every_hand_over_word_but_auto_is_a_hand_over() {
    let Kind::Word { words, default } = HANDOVER.kind else {
        panic!("a word setting");
    };
    assert_eq!(default, "auto");
    for w in words.iter().filter(|w| **w != "auto") {
        assert!(crate::handover::Handover::parse(w).is_some(), "{w}");
    }
    assert_eq!(crate::handover::VAR, HANDOVER.name);
}

#[test]
fn the_tuned_profile_sets_valid_values_of_declared_settings() {
    for (name, value) in RT_TUNED {
        let s = ALL
            .iter()
            .find(|s| s.name == *name)
            .unwrap_or_else(|| panic!("{name} is not declared"));
        s.check_value(Some(value))
            .unwrap_or_else(|e| panic!("{e:#}"));
    }
}

#[test]
fn the_table_declares_each_variable_once() {
    let mut names: Vec<&str> = ALL.iter().map(|s| s.name).collect();
    let prefix = concat!("QU", "AD_");
    assert!(names.iter().all(|n| n.starts_with(prefix)), "{names:?}");
    names.sort();
    names.dedup();
    assert_eq!(names.len(), ALL.len(), "a name declared twice");
    assert!(ALL.iter().all(|s| !s.doc.is_empty()));
    // every `Setting` constant of settings.rs is in ALL
    let source = include_str!("../settings.rs");
    let declared = source
        .lines()
        .filter(|l| l.starts_with("pub const ") && l.ends_with(": Setting = Setting {"))
        .count();
    assert_eq!(declared, ALL.len(), "a Setting constant missing from ALL");
}

#[test]
fn the_command_line_takes_its_variables_and_defaults_from_the_table() {
    use clap::Args;
    let cmd = crate::CommonArgs::augment_args(clap::Command::new("t"));
    let args: Vec<(&str, &str)> = ALL
        .iter()
        .filter_map(|s| match s.kind {
            Kind::Arg { default } => Some((s.name, default)),
            _ => None,
        })
        .collect();
    assert_eq!(args.len(), cmd.get_arguments().count());
    for (name, default) in args {
        let arg = cmd
            .get_arguments()
            .find(|a| a.get_env() == Some(std::ffi::OsStr::new(name)))
            .unwrap_or_else(|| panic!("no argument reads {name}"));
        let defaults: Vec<_> = arg
            .get_default_values()
            .iter()
            .map(|v| v.to_string_lossy())
            .collect();
        assert_eq!(defaults, [default], "{name}");
    }
}

/// The source files of the crate (src/, recursively).
fn sources() -> Vec<(String, String)> {
    let mut files = Vec::new();
    let mut dirs = vec![Path::new(env!("CARGO_MANIFEST_DIR")).join("src")];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                dirs.push(p);
            } else if p.extension().is_some_and(|x| x == "rs") {
                let text = std::fs::read_to_string(&p).unwrap();
                files.push((p.display().to_string(), text));
            }
        }
    }
    assert!(files.len() > 10, "the sources were not found");
    files
}

/// Only settings.rs names a variable in a string literal, and only it reads the environment.
#[test]
fn no_other_file_names_a_variable_or_reads_the_environment() {
    let literal = concat!("\"QU", "AD_");
    let reads = [concat!("env::", "var"), concat!("env", "!(\"QU", "AD_")];
    for (path, text) in sources() {
        if path.ends_with("src/settings.rs") {
            continue;
        }
        for (n, line) in text.lines().enumerate() {
            assert!(
                !line.contains(literal),
                "{path}:{}: a variable's name outside settings.rs (use the table's constant): {line}",
                n + 1
            );
            for r in reads {
                assert!(
                    !line.contains(r),
                    "{path}:{}: reads the environment outside settings.rs: {line}",
                    n + 1
                );
            }
        }
    }
}

#[test]
fn the_table_lists_every_setting_with_its_default_in_aligned_columns() {
    let t = table();
    let lines: Vec<&str> = t.lines().collect();
    assert_eq!(
        lines.len(),
        ALL.len() + 2,
        "header, one row per setting, legend"
    );
    let value_col = lines[0].find("value").unwrap();
    for (s, line) in ALL.iter().zip(&lines[1..]) {
        assert!(line.starts_with(s.name), "{line}");
        assert_eq!(
            line[value_col..].chars().next().map(|c| c != ' '),
            Some(true),
            "{line}"
        );
        assert!(line.contains(&s.default_text()), "{line}");
        if let Some(v) = s.tuned() {
            assert!(line.contains(v), "{line}");
        }
    }
    assert!(ALL.iter().filter(|s| s.tuned().is_some()).count() == RT_TUNED.len());
}
