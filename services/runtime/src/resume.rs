//! Resume files: the last outputs of a stage, saved by the supervisor when the stage died, read
//! by the new instance so that it continues where the old one stopped (state lives in outputs).

use anyhow::{anyhow, Context, Result};
use ipc_types::{Message, Stage, TopicSpec};
use std::path::{Path, PathBuf};

fn file(dir: &Path, stage: Stage, topic: &TopicSpec) -> PathBuf {
    dir.join(format!(
        "resume.{}.{}.bin",
        stage.name(),
        topic.name.replace('/', "_")
    ))
}

/// Saves `msg` for `stage`: the versioned type name, a newline, the message bytes.
pub fn save<T: Message>(dir: &Path, stage: Stage, msg: &T) -> Result<()> {
    let mut bytes = T::versioned_name().as_bytes().to_vec();
    bytes.push(b'\n');
    bytes.extend_from_slice(ipc_types::as_bytes(msg));
    let path = file(dir, stage, T::TOPIC);
    std::fs::write(&path, bytes).with_context(|| format!("cannot write {}", path.display()))
}

/// Loads the saved message of `stage`, if there is one; a file of another layout version or
/// size, or with invalid values, is an error naming the file.
pub fn load<T: Message>(dir: &Path, stage: Stage) -> Result<Option<T>> {
    let path = file(dir, stage, T::TOPIC);
    let Ok(bytes) = std::fs::read(&path) else {
        return Ok(None);
    };
    let nl = bytes
        .iter()
        .position(|b| *b == b'\n')
        .ok_or_else(|| anyhow!("{}: not a resume file", path.display()))?;
    let name = String::from_utf8_lossy(&bytes[..nl]);
    if name != T::versioned_name() {
        anyhow::bail!(
            "{}: holds {name}, this binary needs {}",
            path.display(),
            T::versioned_name()
        );
    }
    let m: T = ipc_types::from_bytes(&bytes[nl + 1..]).ok_or_else(|| {
        anyhow!(
            "{}: {} bytes, expected {}",
            path.display(),
            bytes.len() - nl - 1,
            std::mem::size_of::<T>()
        )
    })?;
    m.validate()
        .map_err(|e| anyhow!("{}: {e}", path.display()))?;
    Ok(Some(m))
}
