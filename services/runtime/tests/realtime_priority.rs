//! When a real-time process takes SCHED_FIFO and its chain CPU: when its loop starts, and it
//! gives them up when the loop ends (RELIABILITY.md). A stage started in flight (a hot swap's
//! shadow, a restart) that opened its topics under SCHED_FIFO on a chain CPU, or an instance
//! retiring in flight that tore its node down there, would cost the chain 4–6 ticks a swap
//! under `--tuned`. A test file of its own: it sets the tuned profile's environment for its
//! process.

use runtime::{sweep_shm, Clock, CommonArgs, Runtime};

fn policy() -> i32 {
    unsafe { libc::sched_getscheduler(0) }
}

fn affinity() -> Vec<usize> {
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        assert_eq!(
            libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set),
            0
        );
        (0..libc::CPU_SETSIZE as usize)
            .filter(|c| libc::CPU_ISSET(*c, &set))
            .collect()
    }
}

/// Whether this thread may take SCHED_FIFO at all (CAP_SYS_NICE); left as it was.
fn may_take_fifo() -> bool {
    let param = libc::sched_param { sched_priority: 5 }; // (what the test asks for)
    let ok = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0;
    let normal = libc::sched_param { sched_priority: 0 };
    unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &normal) };
    ok
}

#[test]
fn real_time_priority_is_taken_when_the_loop_starts_and_given_up_when_it_ends() {
    std::env::set_var("QUAD_RT_PRIORITY", "5");
    std::env::set_var("QUAD_RT_PIN", "chain");
    std::env::remove_var("QUAD_PIN_STAGES");
    let fifo = may_take_fifo();
    let cpus = affinity();
    let pipeline = format!("rtprio-{}", std::process::id());
    let args = CommonArgs {
        pipeline: pipeline.clone(),
        clock: Clock::Realtime,
        instance: 1,
    };
    // the controller: stage 4, CPU cpus[0] of 2
    let mut rt = Runtime::new(ipc_types::Stage::Controller, &args).unwrap();
    let _out = rt.publisher::<ipc_types::Setpoint>().unwrap();
    let opened = (policy(), affinity());
    rt.enter_realtime();
    let looping = (policy(), affinity());
    rt.enter_realtime(); // once only: nothing changes
    let again = (policy(), affinity());
    rt.finish(0).unwrap();
    let finished = policy();
    drop((_out, rt));
    sweep_shm(&pipeline);

    assert_eq!(
        opened.0,
        libc::SCHED_OTHER,
        "not under SCHED_FIFO while opening"
    );
    assert_eq!(opened.1, cpus, "not pinned while opening");
    if !fifo {
        eprintln!("no CAP_SYS_NICE here: SCHED_FIFO and the chain CPU left untested");
        return;
    }
    assert_eq!(
        looping.0,
        libc::SCHED_FIFO,
        "SCHED_FIFO once the loop starts"
    );
    if cpus.len() >= 2 {
        let want = runtime::chain_cpu(ipc_types::Stage::Controller, &cpus).unwrap() as usize;
        assert_eq!(
            looping.1,
            vec![want],
            "on its chain CPU once the loop starts"
        );
    }
    assert_eq!(again, looping);
    assert_eq!(
        finished,
        libc::SCHED_OTHER,
        "the normal scheduler for the teardown"
    );
}
