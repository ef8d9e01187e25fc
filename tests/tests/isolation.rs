//! Isolation: two pipelines with different names fly side by side on one machine (lockstep, no
//! recorder, different seeds) without seeing each other's data — each one's ground truth is
//! bit-identical to the in-process harness run of its own seed, and the two differ — and the
//! shared-memory files of a pipeline are not accessible to other users: every file of its
//! prefix in /dev/shm is owner-only (rw-------), and iceoryx2's management files (node and
//! service descriptions, under `runtime::iox_root()`, a directory in /dev/shm) sit in a
//! directory only the owner can enter and are not writable by group or others.
//!
//! iceoryx2 0.10 creates the domain's `…global_mgmt` segment rw-rw-rw- (hard-coded, no setting);
//! the runtime makes it owner-only once its node exists (`runtime::restrict_shm`). The files
//! are sampled while both pipelines fly, so a file that exists only for a moment may be missed;
//! the global segment lives for the whole run and is always seen.

use integration_tests::*;
use std::collections::BTreeMap;
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

const HOVER_S: &str = "12";

/// Mode bits of every entry of `pipeline` in /dev/shm (recursively, iceoryx2's root among
/// them).
fn modes(pipeline: &str, into: &mut BTreeMap<PathBuf, u32>) {
    let prefix = runtime::prefix_of(pipeline);
    fn visit(dir: &Path, prefix: &str, inside: bool, into: &mut BTreeMap<PathBuf, u32>) {
        for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
            let p = e.path();
            let ours = inside || e.file_name().to_string_lossy().starts_with(prefix);
            let Ok(m) = std::fs::symlink_metadata(&p) else {
                continue;
            };
            if ours {
                into.insert(p.clone(), m.mode() & 0o7777);
            }
            if m.is_dir() {
                visit(&p, prefix, ours, into);
            }
        }
    }
    visit(Path::new("/dev/shm"), &prefix, false, into);
}

#[test]
fn two_pipelines_fly_side_by_side_unseen_and_owner_only() {
    let seeds = [21u64, 22];
    let tags = ["iso-a", "iso-b"];
    let names: Vec<String> = tags.iter().map(|t| pipeline(t)).collect();
    let outs: Vec<PathBuf> = tags.iter().map(|t| scratch(t)).collect();
    let mut children: Vec<_> = (0..2)
        .map(|i| {
            spawn_flightctl(&[
                "run",
                "--pipeline",
                &names[i],
                "--seed",
                &seeds[i].to_string(),
                "--duration",
                HOVER_S,
                "--no-record",
                "--out",
                outs[i].to_str().unwrap(),
                "--quiet",
            ])
        })
        .collect();
    // sample the files of both pipelines while they fly (both at the same time at least once)
    let mut seen: Vec<BTreeMap<PathBuf, u32>> = vec![BTreeMap::new(), BTreeMap::new()];
    let mut both_alive_samples = 0;
    let mut done = [None, None];
    let t0 = Instant::now();
    while done.iter().any(Option::is_none) {
        let alive = processes_of(&names[0]).len() > 1 && processes_of(&names[1]).len() > 1;
        for i in 0..2 {
            modes(&names[i], &mut seen[i]);
        }
        both_alive_samples += alive as usize;
        for i in 0..2 {
            if done[i].is_none() {
                done[i] = children[i].try_wait().unwrap();
            }
        }
        assert!(t0.elapsed() < Duration::from_secs(300), "runs hang");
        std::thread::sleep(Duration::from_millis(25));
    }
    for (i, st) in done.iter().enumerate() {
        assert!(st.unwrap().success(), "pipeline {} failed", names[i]);
        assert_no_shm(&names[i]);
    }
    assert!(
        both_alive_samples > 0,
        "the two pipelines never flew at the same time"
    );

    // each run's truth is its own seed's harness run, bit for bit; the two differ
    let mut truths = vec![];
    for i in 0..2 {
        let dir = run_dir(&outs[i]);
        let s = summary(&dir);
        assert_eq!(s["completed"], true, "{}: {s}", names[i]);
        // flown without the recorder: nothing recorded, so no recording loss to count
        assert!(s["recording_samples_lost"].is_null(), "{}: {s}", names[i]);
        assert_eq!(s["monitor_samples_missed"], 0, "{}: {s}", names[i]);
        let mp = std::fs::read(dir.join("truth.bin")).unwrap();
        let h = outs[i].join("harness-truth.bin");
        flightctl(&[
            "sim",
            "--duration",
            HOVER_S,
            "--seed",
            &seeds[i].to_string(),
            "--truth-out",
            h.to_str().unwrap(),
        ]);
        let hp = std::fs::read(&h).unwrap();
        assert_eq!(mp.len(), hp.len(), "{}: same number of ticks", names[i]);
        assert!(
            mp == hp,
            "{}: truth differs from its own seed's harness run (crosstalk?)",
            names[i]
        );
        truths.push(mp);
    }
    assert!(truths[0] != truths[1], "different seeds must differ");

    // permissions: every shared-memory file owner-only; iceoryx2's root owner-only, nothing in
    // it group/other-writable
    let root = runtime::iox_root();
    assert!(root.starts_with("/dev/shm"), "{}", root.display());
    let root_mode = std::fs::metadata(&root).unwrap().mode() & 0o777;
    assert_eq!(root_mode, 0o700, "{}: {root_mode:o}", root.display());
    for i in 0..2 {
        let shm: Vec<_> = seen[i]
            .iter()
            .filter(|(p, _)| !p.starts_with(&root))
            .collect();
        assert!(
            shm.len() > 10,
            "{}: saw only {} /dev/shm files",
            names[i],
            shm.len()
        );
        assert!(
            shm.iter()
                .any(|(p, _)| p.to_string_lossy().ends_with(".global_mgmt")),
            "{}: the global management segment was never seen",
            names[i]
        );
        let open: Vec<_> = shm.iter().filter(|(_, m)| *m & 0o077 != 0).collect();
        assert!(
            open.is_empty(),
            "{}: /dev/shm files accessible to group/others: {:?}",
            names[i],
            open.iter()
                .map(|(p, m)| format!("{} {:o}", p.display(), m))
                .collect::<Vec<_>>()
        );
        let writable: Vec<_> = seen[i]
            .iter()
            .filter(|(p, m)| p.starts_with(&root) && *m & 0o022 != 0)
            .collect();
        assert!(
            seen[i].len() > shm.len(),
            "{}: no entry of it seen under {}",
            names[i],
            root.display()
        );
        assert!(
            writable.is_empty(),
            "{}: entries under {} writable by group/others: {writable:?}",
            names[i],
            root.display()
        );
        eprintln!(
            "isolation {}: {} /dev/shm files and {} iceoryx2 root entries seen, all owner-only",
            names[i],
            shm.len(),
            seen[i].len() - shm.len()
        );
    }
}

/// The fix itself: a pipeline's world-accessible file is made owner-only, a file of another
/// pipeline (other prefix) is left alone. (That the processes of the same user still open the
/// segment afterwards is shown by the flight above: the stages start after the supervisor.)
#[test]
fn restrict_shm_makes_only_this_pipelines_files_owner_only() {
    use std::os::unix::fs::PermissionsExt;
    let name = pipeline("iso-fix");
    let other = pipeline("iso-other");
    let f = PathBuf::from("/dev/shm").join(format!("{}x.global_mgmt", runtime::prefix_of(&name)));
    let g = PathBuf::from("/dev/shm").join(format!("{}x.global_mgmt", runtime::prefix_of(&other)));
    for p in [&f, &g] {
        std::fs::write(p, [0u8; 16]).unwrap();
        std::fs::set_permissions(p, std::fs::Permissions::from_mode(0o666)).unwrap();
    }
    assert_eq!(runtime::restrict_shm(&name), 1);
    assert_eq!(std::fs::metadata(&f).unwrap().mode() & 0o777, 0o600);
    assert_eq!(std::fs::metadata(&g).unwrap().mode() & 0o777, 0o666);
    assert_eq!(runtime::restrict_shm(&name), 0, "idempotent");
    std::fs::remove_file(&f).unwrap();
    std::fs::remove_file(&g).unwrap();
    assert_no_shm(&name);
    assert_no_shm(&other);
}
