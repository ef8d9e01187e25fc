//! The inputs of the reports: a hash of every source, manifest and config file that decides
//! their numbers (the workspace's crates, their manifests, Cargo.lock, config/ and the plant's
//! profiles). `experiment all` writes it into REPORT.md; a test compares it with the tree's, so
//! a report older than the code fails the suite instead of standing in the repository.
//!
//! The hash is FNV-1a (64 bit) over each file's path relative to the repository and its bytes,
//! in path order: the same on every machine and toolchain.

use anyhow::{Context, Result};
use std::path::{Path, PathBuf};

/// What is hashed: these folders (recursively) and files of the repository.
pub const FOLDERS: &[&str] = &["ipc-types", "plant", "services", "config"];
pub const FILES: &[&str] = &["Cargo.toml", "Cargo.lock"];
/// File endings hashed inside the folders.
const ENDINGS: &[&str] = &[".rs", ".toml", ".csv"];

/// The line of REPORT.md that carries the hash (`<PREFIX><16 hex digits>`).
pub const PREFIX: &str = "Inputs (`flightctl experiment inputs`): fnv64 ";

/// The repository's root when the experiments were built.
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn walk(root: &Path, dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    let entries = std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))?;
    for e in entries {
        let p = e?.path();
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if p.is_dir() {
            if !(name.starts_with("target") || name.starts_with('.')) {
                walk(root, &p, out)?;
            }
        } else if ENDINGS.iter().any(|end| name.ends_with(end)) {
            out.push(p.strip_prefix(root).unwrap_or(&p).to_path_buf());
        }
    }
    Ok(())
}

/// The files hashed, relative to `root`, in the order hashed.
pub fn files(root: &Path) -> Result<Vec<PathBuf>> {
    let mut v = Vec::new();
    for d in FOLDERS {
        walk(root, &root.join(d), &mut v)?;
    }
    v.extend(FILES.iter().map(PathBuf::from));
    v.sort();
    Ok(v)
}

fn fnv(h: &mut u64, bytes: &[u8]) {
    for b in bytes {
        *h ^= *b as u64;
        *h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
}

/// The hash of the reports' inputs under `root`, as 16 hex digits.
pub fn hash(root: &Path) -> Result<String> {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for rel in files(root)? {
        let bytes = std::fs::read(root.join(&rel))
            .with_context(|| format!("reading {}", root.join(&rel).display()))?;
        // the path with `/` separators, so that the hash is the same on every platform
        let name: Vec<String> = rel
            .components()
            .map(|c| c.as_os_str().to_string_lossy().into_owned())
            .collect();
        fnv(&mut h, name.join("/").as_bytes());
        fnv(&mut h, &[0]);
        fnv(&mut h, &(bytes.len() as u64).to_le_bytes());
        fnv(&mut h, &bytes);
    }
    Ok(format!("{h:016x}"))
}

/// The hash a REPORT.md carries, if any.
pub fn recorded(report: &str) -> Option<&str> {
    report
        .lines()
        .find_map(|l| l.strip_prefix(PREFIX))
        .map(str::trim)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_hash_follows_every_byte_and_name_of_the_inputs() {
        let dir = std::env::temp_dir().join(format!("quad-inputs-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        for d in FOLDERS {
            std::fs::create_dir_all(dir.join(d).join("src")).unwrap();
        }
        for f in FILES {
            std::fs::write(dir.join(f), "x").unwrap();
        }
        std::fs::write(dir.join("plant/src/a.rs"), "fn a() {}").unwrap();
        std::fs::write(dir.join("plant/src/notes.md"), "not an input").unwrap();
        std::fs::create_dir_all(dir.join("services/target/x")).unwrap();
        std::fs::write(dir.join("services/target/x/b.rs"), "built").unwrap();
        let h0 = hash(&dir).unwrap();
        assert_eq!(h0.len(), 16);
        assert_eq!(hash(&dir).unwrap(), h0, "deterministic");
        std::fs::write(dir.join("plant/src/notes.md"), "changed").unwrap();
        std::fs::write(dir.join("services/target/x/b.rs"), "rebuilt").unwrap();
        assert_eq!(
            hash(&dir).unwrap(),
            h0,
            "neither a document nor a build is an input"
        );
        std::fs::write(dir.join("plant/src/a.rs"), "fn a() { }").unwrap();
        let h1 = hash(&dir).unwrap();
        assert_ne!(h1, h0, "a changed byte");
        std::fs::rename(dir.join("plant/src/a.rs"), dir.join("plant/src/b.rs")).unwrap();
        assert_ne!(hash(&dir).unwrap(), h1, "a renamed file");
        let report = format!("# R\n\n{PREFIX}{h1}\n\nmore\n");
        assert_eq!(recorded(&report), Some(h1.as_str()));
        assert_eq!(recorded("# R\n"), None);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
