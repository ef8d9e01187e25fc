//! Ping-pong between two processes: raw iceoryx2 (event + WaitSet, or busy-poll) and through
//! the stage runtime (`Output::publish` → `Runtime::run` → the `quad-stage constant` stage).

use crate::launcher;
use anyhow::Result;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use ipc_types::*;
use runtime::iceoryx2;
use runtime::pacing::now_ns;
use runtime::Clock;
use std::time::Duration;

/// The last sample of a run: the peer exits.
const STOP: u64 = u64::MAX;

/// How a side waits for the other's sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// iceoryx2 event, listener in a WaitSet (what `Runtime::run` does without doorbells).
    Event,
    /// Busy-polling the subscriber.
    Poll,
    /// The runtime's futex doorbells (`runtime::bell`), both sides on CPU 0 under
    /// SCHED_BATCH (the lockstep split's placement of the stages).
    Bell,
}

/// Doorbell indices of the two directions.
const PING: usize = 0;
const PONG: usize = 1;

/// Pins the calling thread to CPU 0 under SCHED_BATCH (as the runtime places lockstep
/// stages that share a CPU).
fn pin_batch() {
    launcher::pin_to(0);
    unsafe {
        let p = libc::sched_param { sched_priority: 0 };
        libc::sched_setscheduler(0, libc::SCHED_BATCH, &p);
    }
}

/// The two sides' CPUs of the event and busy-poll rows: one each, so that every run
/// measures the same (cross-CPU) path, whatever the scheduler would have chosen.
const PING_CPU: usize = 0;
const PONG_CPU: usize = 1;

struct Ports {
    publisher: Publisher<ipc::Service, RawImu, ()>,
    subscriber: Subscriber<ipc::Service, RawImu, ()>,
    notifier: Notifier<ipc::Service>,
    listener: Listener<ipc::Service>,
}

fn ports(node: &Node<ipc::Service>, tx: &str, rx: &str) -> Result<Ports> {
    let e = |e: &dyn std::fmt::Debug| anyhow::anyhow!("{e:?}");
    let svc = |n: &str| -> Result<ServiceName> { n.try_into().map_err(|x| e(&x)) };
    let tx_ps = node
        .service_builder(&svc(tx)?)
        .publish_subscribe::<RawImu>()
        .open_or_create()
        .map_err(|x| e(&x))?;
    let rx_ps = node
        .service_builder(&svc(rx)?)
        .publish_subscribe::<RawImu>()
        .open_or_create()
        .map_err(|x| e(&x))?;
    let tx_ev = node
        .service_builder(&svc(tx)?)
        .event()
        .event_id_max_value(0) // as the runtime's events
        .open_or_create()
        .map_err(|x| e(&x))?;
    let rx_ev = node
        .service_builder(&svc(rx)?)
        .event()
        .event_id_max_value(0) // as the runtime's events
        .open_or_create()
        .map_err(|x| e(&x))?;
    Ok(Ports {
        publisher: tx_ps.publisher_builder().create().map_err(|x| e(&x))?,
        subscriber: rx_ps.subscriber_builder().create().map_err(|x| e(&x))?,
        notifier: tx_ev.notifier_builder().create().map_err(|x| e(&x))?,
        listener: rx_ev.listener_builder().create().map_err(|x| e(&x))?,
    })
}

fn node(pipeline: &str) -> Result<Node<ipc::Service>> {
    NodeBuilder::new()
        .config(&runtime::domain_config(pipeline)?)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("{e:?}"))
}

/// A side's way of waking the other and of waiting.
struct Side<'a> {
    mode: Mode,
    ports: &'a Ports,
    ws: &'a WaitSet<ipc::Service>,
    bells: Option<runtime::bell::Bells>,
    /// (the bell this side rings, the bell it sleeps on)
    tx: usize,
    rx: usize,
}

impl Side<'_> {
    /// Sends `m`, and wakes the other side unless it busy-polls.
    fn send(&self, m: RawImu) -> Result<()> {
        self.ports
            .publisher
            .send_copy(m)
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        match (&self.bells, self.mode) {
            (Some(b), _) => b.ring(self.tx),
            (None, Mode::Event) => {
                self.ports
                    .notifier
                    .notify()
                    .map_err(|e| anyhow::anyhow!("{e:?}"))?;
            }
            _ => {}
        }
        Ok(())
    }

    /// The doorbell count before a drain.
    fn snapshot(&self) -> runtime::bell::Snapshot {
        match &self.bells {
            Some(b) => b.snapshot(&[self.rx]),
            None => Default::default(),
        }
    }

    /// Waits for the next wake-up as `Runtime::run` does.
    fn wait(&self, since: &runtime::bell::Snapshot, timeout: Duration) -> Result<()> {
        match (&self.bells, self.mode) {
            (Some(b), _) => {
                b.wait_since(&[self.rx], since, timeout.as_nanos() as u64);
                Ok(())
            }
            (None, Mode::Event) => wait(self.ws, self.ports, timeout),
            _ => {
                std::hint::spin_loop();
                Ok(())
            }
        }
    }
}

/// Places the calling side (`ping`: the bench's) and opens the doorbells in bell mode.
fn bells(pipeline: &str, mode: Mode, ping: bool) -> Result<Option<runtime::bell::Bells>> {
    Ok(match mode {
        Mode::Bell => {
            pin_batch();
            Some(runtime::bell::Bells::open(pipeline)?)
        }
        _ => {
            launcher::pin_to(if ping { PING_CPU } else { PONG_CPU });
            None
        }
    })
}

/// Waits for the next wake-up as `Runtime::run` does (WaitSet, events consumed in the
/// callback).
fn wait(ws: &WaitSet<ipc::Service>, p: &Ports, timeout: Duration) -> Result<()> {
    ws.wait_and_process_once_with_timeout(
        |_| {
            let _ = p.listener.try_wait(|_| {});
            CallbackProgression::Continue
        },
        timeout,
    )
    .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    Ok(())
}

/// The echo side (`flightctl bench-peer`): answers every ping until the STOP sample.
pub fn pong(pipeline: &str, mode: Mode) -> Result<()> {
    let node = node(pipeline)?;
    let p = ports(&node, "bench/pong", "bench/ping")?;
    let ws = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let _g = ws
        .attach_notification(&p.listener)
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let side = Side {
        mode,
        ports: &p,
        ws: &ws,
        bells: bells(pipeline, mode, false)?,
        tx: PONG,
        rx: PING,
    };
    let t0 = std::time::Instant::now();
    loop {
        let since = side.snapshot();
        while let Some(s) = p
            .subscriber
            .receive()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?
        {
            let m = *s.payload();
            if m.header.tick == STOP {
                return Ok(());
            }
            side.send(m)?;
        }
        if t0.elapsed() > Duration::from_secs(120) {
            anyhow::bail!("bench-peer: no STOP within 120 s");
        }
        side.wait(&since, Duration::from_millis(100))?;
    }
}

/// Round trips (ns) of `n` pings to a `flightctl bench-peer` process (this side on a
/// thread of its own: [`Mode::Bell`] pins it).
pub fn raw(n: usize, mode: Mode) -> Result<Vec<u64>> {
    std::thread::scope(|s| s.spawn(|| raw_here(n, mode)).join())
        .map_err(|_| anyhow::anyhow!("ping-pong thread panicked"))?
}

fn raw_here(n: usize, mode: Mode) -> Result<Vec<u64>> {
    let pipeline = format!("bench-pp-{}", std::process::id());
    runtime::sweep_shm(&pipeline);
    let node = node(&pipeline)?;
    let p = ports(&node, "bench/ping", "bench/pong")?;
    let ws = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let _g = ws
        .attach_notification(&p.listener)
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let exe = std::env::current_exe()?;
    let mut child = std::process::Command::new(exe)
        .args(["bench-peer", "--pipeline", &pipeline])
        .args((mode == Mode::Poll).then_some("--poll"))
        .args((mode == Mode::Bell).then_some("--bell"))
        .spawn()?;
    let side = Side {
        mode,
        ports: &p,
        ws: &ws,
        bells: bells(&pipeline, mode, true)?,
        tx: PING,
        rx: PONG,
    };
    let warm = 200;
    let mut rtt = Vec::with_capacity(n);
    let res = (|| -> Result<()> {
        let t_start = std::time::Instant::now();
        for i in 0..(n + warm) as u64 {
            let mut m = RawImu::default();
            m.header.tick = i;
            let mut t = now_ns();
            side.send(m)?;
            'answer: loop {
                let since = side.snapshot();
                while let Some(s) = p
                    .subscriber
                    .receive()
                    .map_err(|e| anyhow::anyhow!("{e:?}"))?
                {
                    if s.payload().header.tick == i {
                        break 'answer;
                    }
                }
                if i == 0 && now_ns() - t > 10_000_000 {
                    // the peer is not connected yet
                    side.send(m)?;
                    t = now_ns();
                }
                if t_start.elapsed() > Duration::from_secs(60) {
                    anyhow::bail!("ping-pong: no answer");
                }
                side.wait(&since, Duration::from_millis(10))?;
            }
            if i >= warm as u64 {
                rtt.push(now_ns() - t);
            }
        }
        Ok(())
    })();
    let mut m = RawImu::default();
    m.header.tick = STOP;
    let _ = side.send(m);
    let _ = child.wait();
    drop(side);
    drop(_g);
    drop(ws);
    drop(p);
    drop(node);
    runtime::sweep_shm(&pipeline);
    res.map(|_| rtt)
}

/// Round trips (ns) through the stage runtime: this process publishes a raw IMU sample
/// with `Output::publish` and waits in `Runtime::run`; `quad-stage constant` (a one-input
/// stage in the stages' shell, `shell::run`) answers with a motor command.
/// `cross_cpu`: this side on CPU 0 and the stage on CPU 1 (the event row, as the raw one);
/// otherwise both are placed by the environment (`QUAD_PIN_STAGES`) or the scheduler.
pub fn stage_runtime(n: usize, cross_cpu: bool) -> Result<Vec<u64>> {
    // on a thread of its own: the runtime places (pins) the thread that creates it
    std::thread::scope(|s| s.spawn(|| stage_runtime_here(n, cross_cpu)).join())
        .map_err(|_| anyhow::anyhow!("ping-pong thread panicked"))?
}

fn stage_runtime_here(n: usize, cross_cpu: bool) -> Result<Vec<u64>> {
    let pipeline = format!("bench-rt-{}", std::process::id());
    let mut cmd = std::process::Command::new(launcher::bin_dir().join("quad-stage"));
    cmd.args(["constant", "--pwm", "0"]);
    if cross_cpu {
        cmd.env("QUAD_PIN_STAGES", PONG_CPU.to_string());
    }
    through_stage::<RawImu, MotorPwm>(&pipeline, cmd, n, Stage::Plant, cross_cpu, |k| RawImu {
        header: Header::at(k),
        ..Default::default()
    })
}

/// Round trips (ns) through the stage process `peer` (started in `pipeline`, lockstep): this
/// process, as `side`, publishes `make(k)` on `I`'s topic and waits in `Runtime::run` for the
/// answer of tick `k` on `O`'s; 200 round trips of warm-up, then `n` measured. `pin`: this side
/// on CPU 0.
pub(super) fn through_stage<I: Message, O: Message>(
    pipeline: &str,
    mut peer: std::process::Command,
    n: usize,
    side: Stage,
    pin: bool,
    make: impl Fn(u64) -> I,
) -> Result<Vec<u64>> {
    use runtime::{CommonArgs, Next, Runtime};
    runtime::sweep_shm(pipeline);
    peer.env("QUAD_PIPELINE", pipeline)
        .env("QUAD_CLOCK", "lockstep")
        .env("RUST_LOG", "warn");
    let mut child = peer.spawn()?;
    let warm = 200u64;
    let mut rtt = Vec::with_capacity(n);
    let res = (|| -> Result<()> {
        let mut rt = Runtime::new(
            side,
            &CommonArgs {
                pipeline: pipeline.to_string(),
                clock: Clock::Lockstep,
                instance: 0,
            },
        )?;
        if pin {
            launcher::pin_to(PING_CPU);
        }
        let mut input = rt.publisher::<I>()?;
        let answer = rt.subscriber::<O>(16, 0)?;
        let (mut k, mut sent_at) = (0u64, 0u64);
        let t_start = std::time::Instant::now();
        let total = n as u64 + warm;
        rt.run(&[&answer], Duration::from_millis(10), |_| {
            let mut got = false;
            while let Some(m) = answer.take()? {
                got |= m.header().tick == k;
            }
            if got {
                if k >= warm {
                    rtt.push(now_ns() - sent_at);
                }
                k += 1;
                if k == total {
                    return Ok(Next::Stop);
                }
            }
            // (until the stage is up: again every 10 ms)
            if got || now_ns() - sent_at > 10_000_000 {
                sent_at = now_ns();
                input.publish(make(k))?;
            }
            if t_start.elapsed() > Duration::from_secs(60) {
                anyhow::bail!("ping-pong through {}: no answer", O::TOPIC.name);
            }
            Ok(Next::Continue)
        })
    })();
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let _ = child.wait();
    runtime::sweep_shm(pipeline);
    res.map(|_| rtt)
}
