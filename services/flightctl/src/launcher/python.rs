//! The interpreter of Python stages: the project's virtual environment (the one
//! `scripts/setup-python.sh` makes, with iceoryx2's bindings), found without set-up.

use anyhow::{bail, Result};
use std::path::{Path, PathBuf};

/// The command that makes the venv, named in every refusal.
pub const SETUP: &str = "scripts/setup-python.sh";

/// The venv's folder when neither `QUAD_PY` nor `QUAD_VENV` is set: `<repo>/target/py-venv`.
fn default_venv() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../target/py-venv")
}

/// The Python of the project's venv: `QUAD_PY` if set, else `QUAD_VENV/bin/python` (both as
/// `source scripts/setup-python.sh` exports them), else `<repo>/target/py-venv/bin/python`.
/// When that interpreter is not there: one line saying how to make it.
pub fn interpreter() -> Result<PathBuf> {
    let nonempty = |k: &str| std::env::var_os(k).filter(|v| !v.is_empty());
    let (py, from) = match (nonempty("QUAD_PY"), nonempty("QUAD_VENV")) {
        (Some(p), _) => (PathBuf::from(p), "QUAD_PY"),
        (None, Some(v)) => (PathBuf::from(v).join("bin/python"), "QUAD_VENV"),
        (None, None) => (default_venv().join("bin/python"), "the project's venv"),
    };
    if !py.is_file() {
        bail!(
            "no Python for Python stages at {} ({from}): make the venv with `{SETUP}` (or point QUAD_PY at a python with iceoryx2==0.10.0)",
            py.display()
        );
    }
    Ok(py)
}

/// Whether a stage's program is a Python interpreter (its first argument is then its file).
pub fn is_python(program: &Path) -> bool {
    program
        .file_name()
        .and_then(|n| n.to_str())
        .is_some_and(|n| n.starts_with("python"))
}
