//! A process whose environment holds a bad value of a runtime setting is refused at start, with
//! an error naming the variable, the value and the allowed values; the functions other crates
//! call before a runtime exists fall back to the default. A test file of its own: it sets
//! variables of its process's environment.

use runtime::settings::{BELLS, DUE_WAIT_US, RT_SPIN_US};
use runtime::{prepare_domain, sweep_shm, Clock, CommonArgs, Runtime};

#[test]
fn a_bad_value_refuses_the_process_and_names_the_variable() {
    let pipeline = format!("badsetting-{}", std::process::id());
    let args = CommonArgs {
        pipeline: pipeline.clone(),
        clock: Clock::Lockstep,
        instance: 1,
    };
    std::env::set_var(BELLS.name, "yes");
    std::env::set_var(RT_SPIN_US.name, "5000");
    let refused = match Runtime::new(ipc_types::Stage::Attitude, &args) {
        Ok(_) => None,
        Err(e) => Some(format!("{e:#}")),
    };
    let run_refused = prepare_domain(&pipeline).err().map(|e| format!("{e:#}"));
    // outside a runtime: the default, and a warning
    let bells = runtime::bells_enabled();
    let rt_spin = runtime::anticipation_ns(Clock::Realtime);
    std::env::set_var(DUE_WAIT_US.name, "5000");
    let due_wait = runtime::settings::due_wait_us();
    for s in [&BELLS, &RT_SPIN_US, &DUE_WAIT_US] {
        std::env::remove_var(s.name);
    }
    // valid again: it starts
    let started = Runtime::new(ipc_types::Stage::Attitude, &args).map(drop);
    sweep_shm(&pipeline);

    let refused = refused.expect("a process with a bad setting must not start");
    assert!(refused.starts_with("attitude cannot start"), "{refused}");
    assert!(
        refused.contains(&format!("{}=`yes`: expected on, off, 1 or 0", BELLS.name)),
        "{refused}"
    );
    assert!(
        refused.contains(&format!(
            "{}=`5000`: expected a whole number from 0 to 1000",
            RT_SPIN_US.name
        )),
        "every bad value is named: {refused}"
    );
    let run_refused = run_refused.expect("a run with a bad setting must not start");
    assert!(run_refused.contains(BELLS.name), "{run_refused}");
    assert!(bells, "the default: doorbells on");
    assert_eq!(rt_spin, 0, "the default: no anticipation");
    assert_eq!(due_wait, 200, "the default: 200 µs");
    started.expect("with valid settings the process starts");
}
