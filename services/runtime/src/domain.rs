//! A pipeline's iceoryx2 domain: its name and prefix, the configuration every process of it
//! uses, the management root, and the sweeps and listings of its files and nodes.

use crate::settings;
use anyhow::{anyhow, Result};
use iceoryx2::prelude::*;
use iceoryx2::service::static_config::messaging_pattern::MessagingPattern;
use iceoryx2_bb_container::string::String as _;
use ipc_types::Stage;

/// Checks a pipeline name: letters, digits and '-' only, so that `<name>_` prefixes never
/// overlap between pipelines.
pub fn check_pipeline_name(name: &str) -> Result<()> {
    if name.is_empty()
        || name.len() > 40
        || !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-')
    {
        anyhow::bail!("pipeline name `{name}` must be 1–40 letters, digits or '-'");
    }
    Ok(())
}

/// The iceoryx2 prefix of a pipeline.
pub fn prefix_of(pipeline: &str) -> String {
    format!("{pipeline}_")
}

/// Where iceoryx2 keeps its management files (node and service descriptions, a few per process
/// and topic): `$QUAD_IOX_ROOT`, else `/dev/shm/quadstack-iceoryx2-<uid>/` — on tmpfs next to the
/// shared memory, one owner-only directory per user. iceoryx2's default, `/tmp/iceoryx2/`, is
/// on the disk here: its directories only ever grow (ext4), and a lockstep run spends ~50 ms
/// more starting its processes there.
pub fn iox_root() -> std::path::PathBuf {
    settings::iox_root().unwrap_or_else(|| {
        format!("/dev/shm/quadstack-iceoryx2-{}", unsafe { libc::geteuid() }).into()
    })
}

/// iceoryx2 configuration of a pipeline's domain: its prefix and the management root
/// ([`iox_root`], created owner-only if missing).
pub fn domain_config(pipeline: &str) -> Result<Config> {
    check_pipeline_name(pipeline)?;
    let mut config = Config::default();
    config.global.prefix = FileName::new(prefix_of(pipeline).as_bytes())
        .map_err(|e| anyhow!("invalid pipeline prefix for `{pipeline}`: {e:?}"))?;
    let root = iox_root();
    if !root.is_dir() {
        use std::os::unix::fs::DirBuilderExt;
        match std::fs::DirBuilder::new().mode(0o700).create(&root) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
            Err(e) => anyhow::bail!("cannot create iceoryx2's root {}: {e}", root.display()),
        }
    }
    // iceoryx2 joins its subdirectories to the root as a string: it must end with '/'
    let mut bytes = root.as_os_str().as_encoded_bytes().to_vec();
    if bytes.last() != Some(&b'/') {
        bytes.push(b'/');
    }
    config.global.set_root_path(
        &Path::new(&bytes).map_err(|e| anyhow!("iceoryx2 root {}: {e:?}", root.display()))?,
    );
    // dead nodes are cleaned once per process, explicitly: by `Runtime::new` right after its
    // node exists (before any service is opened: a restarted stage's dead predecessor goes
    // first) and by the launcher's `prepare_domain`. iceoryx2's own cleanups list the nodes
    // again on node creation, on every service open (28 per stage) and on node drop — each
    // node state it builds formats the whole config — and would be most of a stage's start-up
    // (~60 M instructions, callgrind) and ~2 ms of its exit.
    config.global.node.cleanup_dead_nodes_on_creation = false;
    config.global.node.cleanup_dead_nodes_on_destruction = false;
    config.global.service.cleanup_dead_nodes_on_open = false;
    config
        .defaults
        .publish_subscribe
        .subscriber_expired_connection_buffer = expired_connection_buffer();
    Ok(config)
}

/// A node in `pipeline`'s domain for a client from outside the pipeline (the control client,
/// `flightctl topic`): its signals stay the program's. Returns the domain's config too.
pub fn client_node(pipeline: &str) -> Result<(Config, Node<ipc::Service>)> {
    let config = domain_config(pipeline)?;
    let node = NodeBuilder::new()
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| anyhow!("{e:?}"))?;
    Ok((config, node))
}

/// Connections of publishers that went away with samples still queued, which a subscriber
/// keeps until it has read them: iceoryx2's default is 128, and every `receive` and every
/// `has_samples` walks all of those slots plus one per possible publisher — 130 slots for a
/// topic with two publishers, ~940 instructions per `receive` call (callgrind),
/// most of a lockstep stage's receive cost. A topic has at most `max_publishers` writers alive
/// (16 on the lifecycle topic, 2 elsewhere), and our subscribers copy every sample out at once
/// (no borrows outlive a `take`), so that many expired connections at once cover every
/// publisher of a topic dying with data queued.
pub fn expired_connection_buffer() -> usize {
    widest_publishers()
}

/// The most publishers a topic of the table may have.
fn widest_publishers() -> usize {
    ipc_types::TOPICS
        .iter()
        .map(|t| t.max_publishers)
        .max()
        .unwrap_or(2)
}

/// The entries of `dir` and its subdirectories whose names start with `prefix` (a matching
/// directory is returned, not entered).
fn prefixed_entries(dir: &std::path::Path, prefix: &str) -> Vec<std::path::PathBuf> {
    let mut found = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let p = e.path();
            if e.file_name().to_string_lossy().starts_with(prefix) {
                found.push(p);
            } else if p.is_dir() {
                stack.push(p);
            }
        }
    }
    found
}

/// Removes every shared-memory and service file a pipeline left behind (after a crash or at the
/// end of a run): in /dev/shm (iceoryx2's root among it, [`iox_root`]), in the root if it is
/// elsewhere, and in iceoryx2's default root, `/tmp/iceoryx2` (where a process configured
/// without [`domain_config`] keeps them). Returns the number of files removed.
pub fn sweep_shm(pipeline: &str) -> usize {
    let prefix = prefix_of(pipeline);
    let root = iox_root();
    let mut dirs = vec![std::path::PathBuf::from("/dev/shm")];
    if !root.starts_with("/dev/shm") {
        dirs.push(root);
    }
    dirs.push("/tmp/iceoryx2".into());
    let mut removed = 0;
    for p in dirs.iter().flat_map(|d| prefixed_entries(d, &prefix)) {
        let r = if p.is_dir() {
            std::fs::remove_dir_all(&p)
        } else {
            std::fs::remove_file(&p)
        };
        removed += r.is_ok() as usize;
        // a node's directory (`<root>/nodes/<node id>/`) is named by its id, not the prefix:
        // remove it once its files are gone (`remove_dir` leaves a non-empty one alone)
        if let Some(parent) = p.parent() {
            if parent.parent().and_then(|g| g.file_name()) == Some("nodes".as_ref()) {
                let _ = std::fs::remove_dir(parent);
            }
        }
    }
    removed
}

/// Removes a pipeline's global management segment when it is all that is left of the pipeline
/// in /dev/shm (iceoryx2 creates it with the first node of a domain and never removes it): a
/// control client asking a pipeline that is not running must not leave a file behind. Returns
/// whether it swept.
pub fn sweep_if_only_global_mgmt(pipeline: &str) -> bool {
    let prefix = prefix_of(pipeline);
    let Ok(rd) = std::fs::read_dir("/dev/shm") else {
        return false;
    };
    let names: Vec<String> = rd
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(&prefix))
        .collect();
    if names.is_empty() || !names.iter().all(|n| n.ends_with(".global_mgmt")) {
        return false;
    }
    if alive_nodes(pipeline).unwrap_or(1) > 0 {
        return false;
    }
    sweep_shm(pipeline) > 0
}

/// Number of live nodes (processes) in a pipeline's domain.
pub fn alive_nodes(pipeline: &str) -> Result<usize> {
    let config = domain_config(pipeline)?;
    let mut n = 0;
    Node::<ipc::Service>::list(&config, |state| {
        if matches!(state, NodeState::Alive(_)) {
            n += 1;
        }
        CallbackProgression::Continue
    })
    .map_err(|e| anyhow!("listing nodes of `{pipeline}`: {e:?}"))?;
    Ok(n)
}

/// Instances of the observers (monitor, recorder) whose processes are alive in a pipeline's
/// domain, from their iceoryx2 nodes (named `<stage>-<instance>`). A killed process's node is
/// dead at once (iceoryx2's monitoring token goes with the process).
pub fn alive_observers(pipeline: &str) -> Result<Vec<u64>> {
    let config = domain_config(pipeline)?;
    let observers = [Stage::Monitor.name(), Stage::Recorder.name()];
    let mut found = Vec::new();
    Node::<ipc::Service>::list(&config, |state| {
        if let NodeState::Alive(view) = state {
            use iceoryx2::node::NodeView;
            if let Some(d) = view.details() {
                let name = d.name().as_str();
                if let Some((stage, instance)) = name.rsplit_once('-') {
                    if observers.contains(&stage) {
                        if let Ok(i) = instance.parse() {
                            found.push(i);
                        }
                    }
                }
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| anyhow!("listing nodes of `{pipeline}`: {e:?}"))?;
    Ok(found)
}

/// Prepares a pipeline's domain for a new run: when no process of it is alive, removes every
/// file a crashed run left; otherwise only the resources of dead nodes (iceoryx2's cleanup),
/// so that a client talking to the domain meanwhile is not disturbed. A run whose settings
/// hold a bad value ([`settings::check`]) is refused first, before anything is touched.
pub fn prepare_domain(pipeline: &str) -> Result<()> {
    settings::check()?;
    if alive_nodes(pipeline)? == 0 {
        sweep_shm(pipeline);
    } else {
        let config = domain_config(pipeline)?;
        Node::<ipc::Service>::list(&config, |state| {
            if let NodeState::Dead(view) = state {
                let _ = view.try_remove_stale_resources();
            }
            CallbackProgression::Continue
        })
        .map_err(|e| anyhow!("cleaning dead nodes of `{pipeline}`: {e:?}"))?;
    }
    Ok(())
}

/// Files a pipeline has in /dev/shm (for leak checks).
pub fn shm_files(pipeline: &str) -> Vec<String> {
    let prefix = prefix_of(pipeline);
    std::fs::read_dir("/dev/shm")
        .map(|rd| {
            rd.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with(&prefix))
                .collect()
        })
        .unwrap_or_default()
}

/// A pipeline's entries under iceoryx2's root ([`iox_root`]: node and service descriptions),
/// as paths relative to it (for leak checks).
pub fn root_files(pipeline: &str) -> Vec<String> {
    let root = iox_root();
    prefixed_entries(&root, &prefix_of(pipeline))
        .iter()
        .map(|p| p.strip_prefix(&root).unwrap_or(p).display().to_string())
        .collect()
}

/// Makes a pipeline's files in /dev/shm that this user owns owner-only (0600). iceoryx2 0.10
/// creates the domain's global management segment (`<prefix>…_node.0_10_0.global_mgmt`, the
/// node counter) with `enable_global_access(true)` hard-coded, i.e. rw-rw-rw-, and has no
/// setting for it; every other file it creates is already rw-------. Called once a node exists
/// (the segment is then initialized: iceoryx2 marks initialization by the owner-read bit, which
/// stays set), so other processes of the same user are not affected. Returns how many files
/// it changed.
pub fn restrict_shm(pipeline: &str) -> usize {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    let uid = unsafe { libc::geteuid() };
    let mut changed = 0;
    for f in shm_files(pipeline) {
        let p = std::path::Path::new("/dev/shm").join(f);
        let Ok(m) = std::fs::symlink_metadata(&p) else {
            continue;
        };
        if m.is_file() && m.uid() == uid && m.mode() & 0o077 != 0 {
            let mode = m.mode() & 0o700;
            changed += std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).is_ok()
                as usize;
        }
    }
    changed
}

/// The payload type name of an existing publish-subscribe service, if there is one.
pub fn existing_type_name(config: &Config, service: &str) -> Option<String> {
    let mut found = None;
    let _ = ipc::Service::list(config, |details| {
        if details.static_details.name().as_str() == service {
            if let MessagingPattern::PublishSubscribe(ps) =
                details.static_details.messaging_pattern()
            {
                found = Some(
                    ps.message_type_details()
                        .payload
                        .type_name()
                        .as_str()
                        .to_string(),
                );
                return CallbackProgression::Stop;
            }
        }
        CallbackProgression::Continue
    });
    found
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{at, lockstep_args};
    use crate::{Runtime, Wake};
    use ipc_types::ImuCal;

    /// With the expired-connection buffer cut from iceoryx2's 128 to [`expired_connection_buffer`],
    /// samples of publishers that went away before they were read are still delivered — here
    /// from more departed publishers than the topic has publisher slots (a stage restarted
    /// twice, or swapped, before its consumer woke up).
    #[test]
    fn samples_of_publishers_that_went_away_are_still_read() {
        let pipeline = format!("expired-{}", std::process::id());
        let args = |instance| lockstep_args(&pipeline, instance);
        let rx = Runtime::new(Stage::Attitude, &args(1)).unwrap();
        let input = rx.subscriber::<ImuCal>(16, 0).unwrap();
        let departed = ipc_types::IMU.max_publishers as u64 + 2;
        for p in 0..departed {
            let tx = Runtime::new(Stage::Sensors, &args(10 + p)).unwrap();
            let mut out = tx.publisher::<ImuCal>().unwrap();
            // the subscriber connects without reading (`has_samples` updates its connections),
            // then the samples are sent and the publisher goes away before any is read
            let _ = input.pending();
            for k in 0..2 {
                out.publish(at(2 * p + k)).unwrap();
            }
        }
        let mut ticks = Vec::new();
        while let Some(m) = input.take().unwrap() {
            ticks.push(m.header.tick);
        }
        drop((input, rx));
        sweep_shm(&pipeline);
        assert_eq!(ticks, (0..2 * departed).collect::<Vec<_>>());
        assert!(expired_connection_buffer() as u64 >= departed);
    }
}
