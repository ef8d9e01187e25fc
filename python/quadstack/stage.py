"""Writing a stage of the stack in Python: the runtime's stage protocol, for a stage whose
``step`` maps one sample of its primary input (and the joined secondary samples of that tick)
to its outputs, as the Rust stages do (``services/stages/src/shell.rs``).

A stage file defines::

    def fresh(config):               # the state of a first instance
    def resume(config, last):        # the state after the previous instance's last state output
    def step(state, primary, joined) -> tuple of outputs   # joined: {topic: sample or None}

and ends with ``quadstack.stage.main("attitude", fresh, resume, step)``. The supervisor starts
it (``flightctl run --stage-python attitude=FILE``) with the pipeline's environment
(``QUAD_PIPELINE``, ``QUAD_CLOCK``, ``QUAD_INSTANCE``, ``QUAD_CONFIG``, ``QUAD_IOX_ROOT``) and the
run's ``--set`` overrides; a restarted instance gets ``--resume DIR``.

What the driver does, as the Rust shell does:

* **domain**: iceoryx2's ``global.prefix`` is ``<pipeline>_`` and its root the runtime's
  (``QUAD_IOX_ROOT`` or ``/dev/shm/quadstack-iceoryx2-<uid>/``); every service is opened with the
  topic table's QoS (``messages.QOS``) and the payload's versioned type name; a stage whose
  messages are another layout version than the pipeline's (``QUAD_LAYOUT_VERSION``, set by the
  supervisor) is refused at start with both versions named;
* **lifecycle**: START, a HEARTBEAT every ``HEARTBEAT_TICKS`` ticks stepped, EXIT, on
  ``quad/lifecycle``;
* **lockstep join**: each primary sample is stepped in tick order once every secondary input due
  at that tick (``k % divider == 0``) has its sample of that tick; in real time a secondary is
  the newest sample up to the tick;
* **wake-up**: the iceoryx2 events path — a listener on each input's event service, waited on
  with a timeout (the process sleeps; it never spins). The Rust stages' futex doorbells are not
  rung by Python, so a pipeline with a Python stage runs with ``QUAD_BELLS=0`` (the supervisor
  sets it), where every stage wakes on these events;
* **resume**: from the supervisor's resume file of the state output (``--resume DIR``); samples
  up to its tick are dropped;
* **shadow** (``--shadow-of INSTANCE``, a hot swap): starts from the old instance's newest state
  output, steps with its outputs held back, compares them with the old instance's, announces
  SWAP_READY after ``IN_STEP_TICKS`` compared, and on the old instance's SWAP (the hand-over
  tick) sends its held outputs from that tick on and goes live; a live Python stage answers a
  shadow's SWAP_READY the same way (``runtime::swap``).
"""

import ctypes
import os
import signal
import sys
import time
import tomllib

import iceoryx2 as iox2

from . import messages as m

BUF = 2 * m.RESUME_HISTORY
# the Rust processes' log filter: `warn` (flightctl run --quiet) or quieter hides the info lines
QUIET = os.environ.get("RUST_LOG", "info").lower() in ("warn", "error", "off")


def info(text):
    if not QUIET:
        print(text, file=sys.stderr, flush=True)
IDLE_S = 0.1


class Refused(Exception):
    """A service of the pipeline this stage cannot open (another layout version, other QoS)."""


def domain(pipeline):
    """iceoryx2's configuration of `pipeline`'s domain, as the runtime's ``domain_config``."""
    root = os.environ.get("QUAD_IOX_ROOT") or f"/dev/shm/quadstack-iceoryx2-{os.geteuid()}"
    config = iox2.config.default()
    config.global_cfg.prefix = iox2.FileName.new(pipeline + "_")
    config.global_cfg.root_path = iox2.Path.new(root if root.endswith("/") else root + "/")
    return config


def open_pubsub(node, config, topic):
    cls = m.TOPICS[topic]
    _, history, max_buffer, max_pub, max_sub, max_nodes = m.QOS[topic]
    try:
        return (
            node.service_builder(iox2.ServiceName.new(topic))
            .publish_subscribe(cls)
            .history_size(history)
            .subscriber_max_buffer_size(max_buffer)
            .max_publishers(max_pub)
            .max_subscribers(max_sub)
            .max_nodes(max_nodes)
            .open_or_create()
        )
    except Exception as e:  # iceoryx2 raises one class per failure
        raise Refused(f"topic {topic}: cannot open: {e!r}") from e


def open_event(node, topic):
    _, _, _, max_pub, max_sub, max_nodes = m.QOS[topic]
    return (
        node.service_builder(iox2.ServiceName.new(topic))
        .event()
        .event_id_max_value(0)
        .max_notifiers(max_pub + 2)
        .max_listeners(max_sub + 2)
        .max_nodes(max_nodes + 4)
        .open_or_create()
    )


class Output:
    """A topic's writer: stamps instance and sequence, sends, wakes the readers."""

    def __init__(self, node, config, topic, instance):
        self.topic = topic
        self.publisher = open_pubsub(node, config, topic).publisher_builder().create()
        self.notifier = open_event(node, topic).notifier_builder().create()
        self.instance = instance
        self.seq = 0

    def publish(self, msg):
        self.seq += 1
        msg.header.instance_id = self.instance
        msg.header.seq = self.seq
        sample = self.publisher.loan_uninit()
        sample = sample.write_payload(msg)
        sample.send()
        self.notifier.notify()

    def refresh(self):
        self.publisher.update_connections()


class Input:
    """A topic's reader: samples copied out of shared memory, and the listener of its events."""

    def __init__(self, node, config, topic, history, buffer=BUF):
        self.topic = topic
        self.cls = m.TOPICS[topic]
        svc = open_pubsub(node, config, topic)
        self.subscriber = (
            svc.subscriber_builder().buffer_size(buffer).history_request(history).create()
        )
        self.listener = open_event(node, topic).listener_builder().create()

    def take_all(self):
        out = []
        while True:
            s = self.subscriber.receive()
            if s is None:
                return out
            out.append(self.cls.from_buffer_copy(s.payload().contents))
            s.delete()


def set_text(status, text):
    b = text.encode()[:63].ljust(64, b"\0")
    for i in range(8):
        status.text[i] = int.from_bytes(b[8 * i : 8 * i + 8], "little")


def load_config(sets):
    """gains.toml and vehicle.toml of ``QUAD_CONFIG`` with the ``--set section.key=value``
    overrides, as nested dicts ({"gains": ..., "vehicle": ...})."""
    d = os.environ.get("QUAD_CONFIG") or os.path.join(os.path.dirname(__file__), "../../config")
    cfg = {}
    for name in ("gains", "vehicle"):
        with open(os.path.join(d, name + ".toml"), "rb") as f:
            cfg[name] = tomllib.load(f)
    for kv in sets:
        key, _, value = kv.partition("=")
        parts = key.split(".")
        if parts[0] in ("gains", "vehicle"):
            root, parts = cfg[parts[0]], parts[1:]
        else:
            root = cfg["gains"] if parts[0] in cfg["gains"] else cfg["vehicle"]
        for p in parts[:-1]:
            root = root[p]
        if parts[-1] not in root:
            raise SystemExit(f"--set {kv}: no key `{key}`")
        root[parts[-1]] = tomllib.loads(f"v = {value}")["v"]
    return cfg


def load_resume(folder, stage, topic):
    """The state output the supervisor saved for a restarted instance, if any."""
    path = os.path.join(folder, f"resume.{stage}.{topic.replace('/', '_')}.bin")
    if not os.path.exists(path):
        return None
    raw = open(path, "rb").read()
    name, _, body = raw.partition(b"\n")
    cls = m.TOPICS[topic]
    if name.decode() != cls.type_name():
        raise SystemExit(f"{path}: holds {name.decode()}, this stage needs {cls.type_name()}")
    return cls.from_buffer_copy(body)


def parse_args(argv):
    sets, resume, shadow_of, i = [], None, None, 0
    while i < len(argv):
        a = argv[i]
        if a == "--set":
            sets.append(argv[i + 1])
            i += 2
        elif a == "--resume":
            resume = argv[i + 1]
            i += 2
        elif a == "--shadow-of":
            shadow_of = int(argv[i + 1])
            i += 2
        else:
            i += 1  # the stage's name, as the supervisor passes it
    return sets, resume, shadow_of


def same(a, b):
    """Bitwise equality of two messages, the transport fields (instance, sequence) aside."""
    x, y = type(a).from_buffer_copy(a), type(b).from_buffer_copy(b)
    for msg in (x, y):
        msg.header.instance_id = 0
        msg.header.seq = 0
    return bytes(x) == bytes(y)


def diff(a, b):
    """Largest absolute difference of the f64 words after the header (for the report)."""
    import struct

    n = ctypes.sizeof(a) // 8
    xa, xb = struct.unpack(f"<{n}d", bytes(a)), struct.unpack(f"<{n}d", bytes(b))
    d = 0.0
    for x, y in zip(xa[4:], xb[4:]):
        if x == x and y == y and abs(x) != float("inf") and abs(y) != float("inf"):
            d = max(d, abs(x - y))
    return d


IN_STEP_TICKS = 50  # runtime::swap::IN_STEP_TICKS


def main(stage, fresh, resume, step):
    """Runs `stage` (a name of ``messages.STACK``) until SIGTERM. Exit status 0 on SIGTERM; an
    exception in the stage's code ends the process with it (the supervisor restarts it)."""
    spec = m.STACK[stage]
    theirs = os.environ.get("QUAD_LAYOUT_VERSION")
    if theirs is not None and int(theirs) != m.LAYOUT_VERSION:
        raise SystemExit(
            f"{stage}: this stage's messages are layout version {m.LAYOUT_VERSION}, the pipeline's "
            f"are layout version {theirs}: regenerate python/quadstack/messages.py with "
            f"`flightctl schema --python` from the pipeline's build"
        )
    sets, resume_dir, shadow_of = parse_args(sys.argv[1:])
    config = load_config(sets)
    pipeline = os.environ.get("QUAD_PIPELINE", "quad")
    lockstep = os.environ.get("QUAD_CLOCK", "lockstep") == "lockstep"
    instance = int(os.environ.get("QUAD_INSTANCE", "0")) or (os.getpid() << 16 | m.STAGES[stage])
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))

    cfg = domain(pipeline)
    node = (
        iox2.NodeBuilder.new()
        .name(iox2.NodeName.new(f"{stage}-{instance}"))
        .config(cfg)
        .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
        .create(iox2.ServiceType.Ipc)
    )
    lifecycle = Output(node, cfg, "quad/lifecycle", instance)
    steps, last_tick, last_beat = 0, 0, None

    def announce(event, status=0, text=""):
        s = m.StageStatus()
        s.header.tick = last_tick
        s.header.sim_time_ns = int(round(last_tick * m.TICK_S * 1e9))
        s.stage = m.STAGES[stage]
        s.event = m.LIFECYCLE[event]
        s.pid = os.getpid()
        s.status = status
        s.steps = steps
        s.layout_version = m.LAYOUT_VERSION
        set_text(s, text)
        lifecycle.publish(s)

    primary = Input(node, cfg, spec["primary"], m.RESUME_HISTORY)
    secondary = [Input(node, cfg, t, m.RESUME_HISTORY) for t in spec["secondary"]]
    outputs = [Output(node, cfg, t, instance) for t in spec["outputs"]]
    # the hand-over: as the old instance, a shadow's SWAP_READY; as a shadow, the old one's
    # state outputs and its SWAP
    life = Input(node, cfg, "quad/lifecycle", 0, 64)
    watch = None
    if shadow_of is not None:
        watch = Input(node, cfg, spec["outputs"][0], 1, m.QOS[spec["outputs"][0]][2])
    held = [] if shadow_of is not None else None  # a shadow's outputs, not sent
    live_from = None
    seen, mine = [], []  # the old instance's state outputs and ours, not yet compared
    compared = identical = 0
    max_diff = 0.0
    ready = False
    last = load_resume(resume_dir, stage, spec["outputs"][0]) if resume_dir else None
    if shadow_of is not None:
        state, done = None, None
    else:
        state = resume(config, last) if last is not None else fresh(config)
        done = last.header.tick if last is not None else None
    queue = []  # primary samples, in tick order
    joined = {t: [] for t in spec["secondary"]}
    announce("start", text=f"{sys.executable} {os.path.abspath(sys.argv[0])}")
    role = f", shadow of {shadow_of}" if shadow_of is not None else ""
    info(f"{stage} (python) started (instance {instance}, pipeline {pipeline}{role})")

    def due(topic, k):
        divider = m.QOS[topic][0]
        return divider != 0 and k % divider == 0

    def send(port, msg):
        if held is not None:
            held.append((port, msg))
            del held[: max(0, len(held) - 64 * len(outputs))]
        elif live_from is None or msg.header.tick >= live_from:
            port.publish(msg)

    try:
        while not stop:
            try:
                primary.listener.timed_wait(iox2.Duration.from_secs_f64(IDLE_S))
            except Exception as e:  # SIGTERM/SIGINT interrupt the wait: the loop ends
                if "InterruptSignal" not in repr(e) and "InterruptSignal" not in str(e):
                    raise
                continue
            for inp in secondary + [life] + ([watch] if watch else []):
                inp.listener.try_wait()
            got = primary.take_all()
            queue.extend(got)
            for inp in secondary:
                joined[inp.topic].extend(inp.take_all())
            queue.sort(key=lambda p: p.header.tick)
            news = life.take_all()
            if held is None:
                # a shadow of this instance is ready: hand over at the next tick, and stop
                mine_ready = [x for x in news if x.event == m.LIFECYCLE["swap_ready"]
                              and x.stage == m.STAGES[stage] and x.status == instance]
                if mine_ready and steps > 0:
                    h = last_tick + 1
                    announce("swap", h, f"to {mine_ready[0].header.instance_id} at {h}")
                    info(f"{stage} (python): handing over at tick {h}")
                    break
            else:
                seen.extend(x for x in watch.take_all() if x.header.instance_id == shadow_of)
                if state is None:
                    # start from the old instance's newest output whose next tick is at hand
                    front = queue[0].header.tick if queue else None
                    pick = [x for x in seen if front is not None and front <= x.header.tick + 1]
                    if not pick:
                        continue
                    last = pick[-1]
                    state, done = resume(config, last), last.header.tick
                    seen = [x for x in seen if x.header.tick > done]
            if done is not None:
                queue = [p for p in queue if p.header.tick > done]
            while queue:
                k = queue[0].header.tick
                samples = {}
                ready_k = True
                for t, q in joined.items():
                    q.sort(key=lambda s: s.header.tick)
                    if lockstep:
                        if due(t, k):
                            at = [s for s in q if s.header.tick == k]
                            if not at:
                                ready_k = False
                                break
                            samples[t] = at[0]
                        else:
                            samples[t] = None
                    else:
                        upto = [s for s in q if s.header.tick <= k]
                        samples[t] = upto[-1] if upto else None
                if not ready_k:
                    break
                for t in joined:
                    joined[t] = [s for s in joined[t] if s.header.tick > k]
                p = queue.pop(0)
                outs = step(state, p, samples)
                if held is not None:
                    mine.append(outs[0])
                for port, msg in zip(outputs, outs):
                    send(port, msg)
                steps += 1
                done = last_tick = k
                if last_beat is None or k >= last_beat + m.HEARTBEAT_TICKS:
                    last_beat = k
                    announce("heartbeat")
            if held is not None:
                # compare our state outputs with the old instance's, tick by tick
                while mine and seen:
                    a, b = mine[0], seen[0]
                    if a.header.tick < b.header.tick:
                        mine.pop(0)
                    elif b.header.tick < a.header.tick:
                        seen.pop(0)
                    else:
                        compared += 1
                        if same(a, b):
                            identical += 1
                        else:
                            max_diff = max(max_diff, diff(a, b))
                        mine.pop(0)
                        seen.pop(0)
                if not ready and compared >= IN_STEP_TICKS and not queue:
                    ready = True
                    text = f"{identical}/{compared} same, max diff {max_diff:.3e}"
                    announce("swap_ready", shadow_of, text)
                    info(f"{stage} (python): in step with {shadow_of} ({text}); ready")
                for x in news if ready else []:
                    if x.stage != m.STAGES[stage] or x.header.instance_id != shadow_of:
                        continue
                    if x.event == m.LIFECYCLE["exit"]:
                        raise RuntimeError("the instance being replaced exited without handing over")
                    if x.event == m.LIFECYCLE["swap"]:
                        h = x.status
                        kept, held = held, None
                        live_from = h
                        for port, msg in kept:
                            send(port, msg)
                        info(f"{stage} (python): took over from instance {shadow_of} at tick {h} "
                             f"({identical}/{compared} shadow outputs identical)")
                        shadow_of = None
                        break
            if not got:
                for o in outputs:
                    o.refresh()
    except Exception as e:
        announce("exit", 1, f"{type(e).__name__}: {e}"[:63])
        raise
    announce("exit")
    info(f"{stage} (python) exits after {steps} steps")
