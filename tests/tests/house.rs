//! The house in order: the documents and the code speak of the project as it is now. A line
//! that tells the development's history (a numbered work period, a numbered item or issue,
//! what an inspection of the code asked for) says nothing about what the code does and goes
//! stale at once; that history belongs to git's log. The first test walks the tree (sources, scripts, documents)
//! and lists, file:line, every line that holds such a word.
//!
//! The second keeps the documents and scripts honest about the environment: every variable
//! with the project's prefix named anywhere in a .rs, .sh or .md file must be declared in the
//! runtime's settings table (`services/runtime/src/settings.rs`) or be one of the few that
//! another program reads, listed below with the file that reads it.
//!
//! The third keeps the committed reports honest: REPORT.md carries the hash of the code and
//! config it was measured with, and it must be the tree's (`scripts/report.sh` regenerates it).
//!
//! The words are built from pieces so that this file does not trip its own test.

use integration_tests::repo_root;

/// Whole words (case-insensitive) that tell history.
const WORDS: [&str; 3] = [
    concat!("ses", "sion"),
    concat!("ses", "sions"),
    concat!("re", "view"),
];

/// Words that tell history when a number follows them (white space, an optional `#`, digits).
const NUMBERED: [&str; 2] = [concat!("it", "em"), concat!("is", "sue")];

/// Lines allowed to hold one of the words because it is a technical term there: (path from the
/// repository's root, text of the line). Keep it narrow: one entry per line, naming its text.
const ALLOWED: &[(&str, &str)] = &[];

/// Variables with the project's prefix that programs other than the runtime read, each with a
/// file that reads it (checked: the file names it, and the runtime's table does not).
const READ_ELSEWHERE: [(&str, &str); 14] = [
    ("QUAD_CONFIG", "services/config/src/lib.rs"),
    ("QUAD_PIN", "services/flightctl/src/launcher/placement.rs"),
    ("QUAD_PLANT_STATS", "plant/src/bin/plant.rs"),
    ("QUAD_PLANT_LATENCY_CSV", "plant/src/bin/plant.rs"),
    ("QUAD_TEST_LOG_DIR", "tests/src/lib.rs"),
    ("QUAD_SKIP_BUILD", "scripts/launch.sh"),
    ("QUAD_APT_PACKAGES", "scripts/setup-python.sh"),
    ("QUAD_BASE_PYTHON", "scripts/setup-python.sh"),
    ("QUAD_PY", "scripts/setup-python.sh"),
    ("QUAD_PY_REQUIREMENTS", "scripts/setup-python.sh"),
    ("QUAD_SKIP_APT", "scripts/setup-python.sh"),
    ("QUAD_VENV", "scripts/setup-python.sh"),
    ("QUAD_VENV_RESOLVED", "scripts/setup-python.sh"),
    ("QUAD_RERUN", "tests/python/check_mcap.py"),
];

/// Directories the walk skips: build output, git, the generated reports, virtual environments.
fn skipped(dir: &str) -> bool {
    dir.starts_with("target")
        || matches!(dir, ".git" | "reports" | "node_modules" | ".venv" | "venv")
}

/// Every file of the tree whose name ends in one of `extensions`, as (path from the repository's
/// root, text), sorted by path.
fn files(extensions: &[&str]) -> Vec<(String, String)> {
    let root = repo_root();
    let mut found = Vec::new();
    let mut dirs = vec![root.clone()];
    while let Some(dir) = dirs.pop() {
        let entries = std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
        for entry in entries.flatten() {
            let Ok(kind) = entry.file_type() else {
                continue;
            };
            let path = entry.path();
            let name = entry.file_name().to_string_lossy().into_owned();
            if kind.is_dir() {
                if !skipped(&name) {
                    dirs.push(path);
                }
                continue;
            }
            let wanted = path
                .extension()
                .and_then(|x| x.to_str())
                .is_some_and(|x| extensions.contains(&x));
            if !kind.is_file() || !wanted {
                continue;
            }
            let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            let relative = path
                .strip_prefix(&root)
                .unwrap_or(&path)
                .display()
                .to_string();
            found.push((relative, String::from_utf8_lossy(&bytes).into_owned()));
        }
    }
    found.sort();
    assert!(
        found.len() > 20,
        "only {} files found under {}",
        found.len(),
        root.display()
    );
    found
}

fn is_word_char(c: char) -> bool {
    c.is_alphanumeric() || c == '_'
}

/// The history words of `line`, each as it is written there (with its number, if any).
fn history_in(line: &str) -> Vec<String> {
    let chars: Vec<char> = line.chars().collect();
    let mut found = Vec::new();
    let mut i = 0;
    while i < chars.len() {
        if !is_word_char(chars[i]) {
            i += 1;
            continue;
        }
        let start = i;
        while i < chars.len() && is_word_char(chars[i]) {
            i += 1;
        }
        let written: String = chars[start..i].iter().collect();
        let word = written.to_lowercase();
        if WORDS.contains(&word.as_str()) {
            found.push(written);
        } else if NUMBERED.contains(&word.as_str()) {
            let mut j = i;
            while j < chars.len() && chars[j].is_whitespace() {
                j += 1;
            }
            if j == i {
                continue;
            }
            if j < chars.len() && chars[j] == '#' {
                j += 1;
            }
            let digits = j;
            while j < chars.len() && chars[j].is_ascii_digit() {
                j += 1;
            }
            if j > digits {
                found.push(chars[start..j].iter().collect());
            }
        }
    }
    found
}

/// The variable names with the project's prefix in `text`: the prefix at the start of a word,
/// then capitals, digits and underscores. A name that ends in `_` is a prefix of names.
fn variables_in(text: &str) -> Vec<&str> {
    let prefix = concat!("QU", "AD_");
    let bytes = text.as_bytes();
    let mut names = Vec::new();
    let mut from = 0;
    while let Some(at) = text[from..].find(prefix) {
        let start = from + at;
        let mut end = start + prefix.len();
        while end < bytes.len()
            && (bytes[end].is_ascii_uppercase()
                || bytes[end].is_ascii_digit()
                || bytes[end] == b'_')
        {
            end += 1;
        }
        let starts_a_word =
            start == 0 || !(bytes[start - 1].is_ascii_alphanumeric() || bytes[start - 1] == b'_');
        if starts_a_word {
            names.push(&text[start..end]);
        }
        from = end;
    }
    names
}

#[test]
fn no_file_tells_the_development_history() {
    let mut hits = Vec::new();
    for (path, text) in files(&["rs", "md", "toml", "sh", "py", "txt"]) {
        for (n, line) in text.lines().enumerate() {
            let words = history_in(line);
            if words.is_empty() || ALLOWED.iter().any(|(p, l)| path == *p && line.contains(*l)) {
                continue;
            }
            hits.push(format!(
                "{path}:{}: {}: {}",
                n + 1,
                words.join(", "),
                line.trim()
            ));
        }
    }
    assert!(
        hits.is_empty(),
        "lines that tell the development's history (say what the code does and why; the \
         history is in git's log):\n{}",
        hits.join("\n")
    );
}

#[test]
fn the_history_matcher_finds_whole_words_and_numbered_ones_only() {
    let s = concat!("Ses", "sion");
    let r = concat!("re", "view");
    let it = concat!("It", "em");
    let is = concat!("is", "sue");
    for line in [
        format!("{s} 17's table"),
        format!("{s}s 5 to 12"),
        format!("after its {r}'s fixes"),
        format!("{}: fine", r.to_uppercase()),
        format!("({it} 43)"),
        format!("see {is} #8"),
        format!("{is}  8, again"),
    ] {
        assert!(!history_in(&line).is_empty(), "must be found: {line}");
    }
    for line in [
        format!("{s}less"),
        format!("x{s}"),
        format!("{r}er"),
        format!("{it}s 3"),
        format!("{it} a"),
        format!("{it}8"),
        format!("{is}d 8"),
        format!("{is} #x"),
    ] {
        assert!(history_in(&line).is_empty(), "must not be found: {line}");
    }
    assert_eq!(
        history_in(&format!("{is} #12 and {it} 3")),
        [format!("{is} #12"), format!("{it} 3")]
    );
}

#[test]
fn every_variable_the_tree_names_is_declared_or_read_elsewhere() {
    let declared: Vec<&str> = runtime::settings::ALL.iter().map(|s| s.name).collect();
    let root = repo_root();
    for (name, owner) in READ_ELSEWHERE {
        let text = std::fs::read_to_string(root.join(owner))
            .unwrap_or_else(|e| panic!("{owner}, the reader of {name}: {e}"));
        assert!(
            variables_in(&text).contains(&name),
            "{name} is listed as read by {owner}, which does not name it"
        );
        assert!(
            !declared.contains(&name),
            "{name} is in the runtime's settings table: drop it from READ_ELSEWHERE"
        );
    }
    let known = |v: &str| {
        declared.contains(&v)
            || READ_ELSEWHERE.iter().any(|(n, _)| *n == v)
            || (v.ends_with('_') && declared.iter().any(|d| d.starts_with(v)))
    };
    let mut unknown = Vec::new();
    for (path, text) in files(&["rs", "sh", "md"]) {
        for (n, line) in text.lines().enumerate() {
            for v in variables_in(line) {
                if !known(v) {
                    unknown.push(format!("{path}:{}: {v}", n + 1));
                }
            }
        }
    }
    assert!(
        unknown.is_empty(),
        "variables named but neither declared in services/runtime/src/settings.rs nor in \
         READ_ELSEWHERE (tests/tests/house.rs) with the file that reads them:\n{}",
        unknown.join("\n")
    );
}

/// The committed report was measured with the code and config as they are: REPORT.md carries
/// the hash of the inputs `experiment all` ran on, and it must be the tree's.
#[test]
fn the_committed_report_was_measured_with_the_current_code() {
    let report = std::fs::read_to_string(repo_root().join("reports/REPORT.md")).unwrap();
    let prefix = "Inputs (`flightctl experiment inputs`): fnv64 ";
    let recorded = report
        .lines()
        .find_map(|l| l.strip_prefix(prefix))
        .map(str::trim)
        .expect("REPORT.md names the hash of its inputs");
    let now = integration_tests::flightctl(&["experiment", "inputs"]);
    assert_eq!(
        recorded,
        now.trim(),
        "reports/ were measured with other code or config than the tree's: regenerate them with \
         `flightctl experiment all` (scripts/report.sh)"
    );
}
