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
* **wake-up**: the pipeline's own mode, found as the Rust runtime finds it: the futex doorbells
  (``runtime::bell``) unless ``QUAD_BELLS=0`` or the kernel lacks ``futex_waitv``; else the
  iceoryx2 events (a WaitSet on the inputs' listeners). Every output notifies its iceoryx2 event
  and, with doorbells, rings its bell (and in lockstep the due-tick bell of ``DUE``); the stage
  sleeps on the bells of the inputs that complete a step (the primary, a secondary computed
  beside it, the lifecycle topic and, as a shadow, the old instance's output), at most
  ``BELL_SLEEP_MAX_S`` (the process sleeps; it never spins);
* **resume**: from the supervisor's resume file of the state output (``--resume DIR``); samples
  up to its tick are dropped;
* **shadow** (``--shadow-of INSTANCE``, a hot swap): starts from the old instance's newest state
  output, steps with its outputs held back, compares them with the old instance's, announces
  SWAP_READY after ``IN_STEP_TICKS`` compared, and on the old instance's SWAP (the hand-over
  tick) sends its held outputs from that tick on and goes live; a live Python stage answers a
  shadow's SWAP_READY the same way (``runtime::swap``).
"""

import ctypes
import mmap
import os
import platform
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


# runtime::bell: (input, output) pairs whose input rings a due-tick bell of its own on the ticks
# where the output is due (the slots after the topics' bells and the control word)
DUE = [("quad/attitude", "quad/height")]
# runtime::wake::bell_sleep_max: the longest sleep on the bells (lockstep, real time)
BELL_SLEEP_MAX_S = {True: 0.020, False: 0.005}

_libc = ctypes.CDLL(None, use_errno=True)
_libc.syscall.restype = ctypes.c_long
SYS_FUTEX = {"x86_64": 202, "aarch64": 98}.get(platform.machine())
SYS_FUTEX_WAITV = 449
FUTEX_WAKE_OP = 5
FUTEX2_SIZE_U32 = 0x02
CLOCK_MONOTONIC = 1


def _futex_op_add(n):
    """FUTEX_OP(FUTEX_OP_ADD, n, FUTEX_OP_CMP_EQ, 0): the kernel's atomic add on a word."""
    return (1 << 28) | ((n & 0xFFF) << 12)


class _Waitv(ctypes.Structure):
    _fields_ = [("val", ctypes.c_uint64), ("uaddr", ctypes.c_uint64),
                ("flags", ctypes.c_uint32), ("reserved", ctypes.c_uint32)]


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class Bells:
    """The pipeline's futex doorbells (``services/runtime/src/bell.rs``), the same file and
    protocol: per topic (indexed like ``messages.TOPICS``) a 64-byte line holding ``seq`` and
    ``waiters`` (u32 each), then a control word, then the due-tick bells of ``DUE``.

    Python has no atomic read-modify-write on shared memory, so the kernel does them:
    ``FUTEX_WAKE_OP`` adds to a word atomically (a full barrier) and wakes the word's sleepers
    in the same call. A ring is one such call (seq += 1, wake every sleeper; the Rust side skips
    the call when ``waiters`` is 0); a stage registers in ``waiters`` the same way, before its
    first ``futex_waitv`` compares the counts read before a drain (``register``)."""

    LINE = 64

    def __init__(self, pipeline):
        if SYS_FUTEX is None:
            raise OSError(f"futex numbers unknown on {platform.machine()}")
        if self._waitv(None, 0, None) == -1 and ctypes.get_errno() == 38:  # ENOSYS
            raise OSError("futex_waitv is not supported by this kernel")
        self.n = len(m.TOPICS) + 1 + len(DUE)
        size = self.n * self.LINE
        path = f"/dev/shm/{pipeline}_quad_bells_v{m.LAYOUT_VERSION}"
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            # growing is idempotent (zero-filled), and two creators agree on the size
            if os.fstat(fd).st_size < size:
                os.ftruncate(fd, size)
            self.mm = mmap.mmap(fd, size, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
        finally:
            os.close(fd)
        self.words = (ctypes.c_uint32 * (size // 4)).from_buffer(self.mm)
        self.base = ctypes.addressof(self.words)

    @staticmethod
    def _waitv(arr, n, ts):
        return _libc.syscall(ctypes.c_long(SYS_FUTEX_WAITV), arr, ctypes.c_uint(n),
                             ctypes.c_uint(0), ts, ctypes.c_int(CLOCK_MONOTONIC))

    def _wake_add(self, wake_addr, nr_wake, add_addr, n):
        _libc.syscall(ctypes.c_long(SYS_FUTEX), ctypes.c_void_p(wake_addr),
                      ctypes.c_int(FUTEX_WAKE_OP), ctypes.c_int(nr_wake), ctypes.c_void_p(0),
                      ctypes.c_void_p(add_addr), ctypes.c_uint(_futex_op_add(n)))

    def seq_addr(self, slot):
        return self.base + slot * self.LINE

    def ring(self, slot):
        """After a sample was sent: its topic's count + 1, and every sleeper on it woken."""
        a = self.seq_addr(slot)
        self._wake_add(a, 0x7FFFFFFF, a, 1)

    def snapshot(self, slots):
        return [self.words[s * self.LINE // 4] for s in slots]

    def register(self, slots, n=1):
        """Counts this process among the sleepers of `slots` (``n = -1``: no longer). A Python
        stage stays registered on the bells it sleeps on for as long as it runs, instead of
        around every sleep as the Rust stages do: two system calls per bell and sleep saved
        here, for a futex wake per sample its publishers would otherwise skip."""
        for s in slots:
            a = self.seq_addr(s) + 4
            self._wake_add(a, 0, a, n)

    def wait_since(self, slots, since, timeout_s):
        """Sleeps until a bell of `slots` (registered) rings after `since` was taken (at once if
        one rang since), a signal arrives, or the timeout passes; True unless it timed out."""
        n = len(slots)
        arr = (_Waitv * n)()
        for i, (s, v) in enumerate(zip(slots, since)):
            arr[i].val, arr[i].uaddr, arr[i].flags = v, self.seq_addr(s), FUTEX2_SIZE_U32
        deadline = time.clock_gettime_ns(time.CLOCK_MONOTONIC) + int(timeout_s * 1e9)
        ts = _Timespec(deadline // 1_000_000_000, deadline % 1_000_000_000)
        rc = self._waitv(arr, n, ctypes.byref(ts))
        return rc >= 0 or ctypes.get_errno() != 110  # ETIMEDOUT


def topic_slot(topic):
    return list(m.TOPICS).index(topic)


def due_slot(topic):
    """The due-tick bell a writer of `topic` also rings and the output it rings for, if any."""
    for i, (inp, out) in enumerate(DUE):
        if inp == topic:
            return len(m.TOPICS) + 1 + i, out
    return None


def bells_enabled():
    """``QUAD_BELLS`` (runtime::settings::BELLS: on unless off/0), as the Rust runtime reads it."""
    v = os.environ.get("QUAD_BELLS")
    if v is None:
        return True
    v = v.strip()
    if v in ("on", "1"):
        return True
    if v in ("off", "0"):
        return False
    print(f"QUAD_BELLS={v!r}: expected on, off, 1 or 0; using on", file=sys.stderr)
    return True


def open_bells(pipeline):
    """The pipeline's doorbells, if enabled and the kernel has them (``runtime::wake``)."""
    if not bells_enabled():
        return None
    try:
        return Bells(pipeline)
    except OSError as e:
        info(f"no doorbells ({e}): waiting on iceoryx2 events")
        return None


class Output:
    """A topic's writer: stamps instance and sequence, sends, wakes the readers (the iceoryx2
    event, and the doorbells when the pipeline has them)."""

    def __init__(self, node, config, topic, instance, bells=None, lockstep=False):
        self.topic = topic
        self.publisher = open_pubsub(node, config, topic).publisher_builder().create()
        self.notifier = open_event(node, topic).notifier_builder().create()
        self.instance = instance
        self.seq = 0
        self.bells = bells
        self.slot = topic_slot(topic)
        self.due = due_slot(topic) if lockstep else None

    def publish(self, msg):
        self.seq += 1
        msg.header.instance_id = self.instance
        msg.header.seq = self.seq
        sample = self.publisher.loan_uninit()
        sample = sample.write_payload(msg)
        sample.send()
        # (the bells first: a consumer asleep on them reads the sample a few µs sooner)
        if self.bells is not None:
            self.bells.ring(self.slot)
            if self.due is not None:
                divider = m.QOS[self.due[1]][0]
                if divider != 0 and msg.header.tick % divider == 0:
                    self.bells.ring(self.due[0])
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


def differing(a, b):
    """The fields in which two messages differ (for the log)."""
    return [f for f, _ in type(a)._fields_
            if f != "header" and _value(getattr(a, f)) != _value(getattr(b, f))]


def _value(v):
    return list(v) if hasattr(v, "__len__") else v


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


def held_outputs(last, header, classes):
    """The answer to a primary sample that failed validation, as the Rust stages give it: the
    last outputs (none yet: zeroed ones) with the sample's header."""
    outs = []
    for i, cls in enumerate(classes):
        o = cls.from_buffer_copy(last[i]) if last is not None and last[i] is not None else cls()
        o.header = header
        outs.append(o)
    return tuple(outs)


def push_all(q, samples):
    """Queues samples, a second one of a tick already queued dropped as a repeat (the first to
    arrive is kept, as runtime::Pending keeps it)."""
    have = {x.header.tick for x in q}
    for x in samples:
        if x.header.tick not in have:
            have.add(x.header.tick)
            q.append(x)


def default_can_start(j, queue, joined):
    """``StageLogic::can_start``'s default: every input from ``j + 1`` on is at hand."""
    return bool(queue) and queue[0].header.tick <= j + 1 and all(
        q and q[0].header.tick <= j + 1 for q in joined.values()
    )


def newest_upto(joined, j):
    """The newest sample of each secondary input up to tick `j` (what a resumed stage joins)."""
    out = {}
    for t, q in joined.items():
        upto = [s for s in q if s.header.tick <= j]
        out[t] = max(upto, key=lambda s: s.header.tick) if upto else None
    return out


def main(stage, fresh, resume, step, reject=None, command=None, events=None, can_start=None):
    """Runs `stage` (a name of ``messages.STACK``) until SIGTERM. Exit status 0 on SIGTERM; an
    exception in the stage's code ends the process with it (the supervisor restarts it).

    Every input sample is validated first (``messages.validate``, the Rust messages' bounds): an
    invalid secondary sample counts as absent, an invalid primary one is not stepped but answered
    by ``reject(state, primary, joined)`` (default: the last outputs with its header); each is
    counted, and logged with a REJECTED_INPUT event once per burst (the 1st, 2nd, 4th, ...).

    ``resume(config, last)`` may take a third argument, the newest secondary samples up to the
    last output's tick (``{topic: sample or None}``, from the supervisor's resume files or, as a
    shadow, from the queues). A stage with commands (``messages.STACK``'s ``commands``) gives
    ``command(state, cmd, tick) -> ack or None`` (applied in the order sent on the first step at
    or after ``cmd.apply_tick``, before it; an ack is sent by a live instance only);
    ``events(state, outputs) -> [(event, status, text)]`` are lifecycle events of a live
    instance's step; ``can_start(j, queue, joined)`` tells a shadow whether it can start from
    the old instance's output of tick ``j`` (default: every input from ``j + 1`` on at hand)."""
    import inspect

    takes_joined = len(inspect.signature(resume).parameters) >= 3
    can_start = can_start or default_can_start

    def resumed(last, joined_last):
        return resume(config, last, joined_last) if takes_joined else resume(config, last)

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
    bells = open_bells(pipeline)
    lifecycle = Output(node, cfg, "quad/lifecycle", instance, bells, lockstep)
    steps, last_tick, last_beat, rejected = 0, 0, None, 0

    def announce(event, status=0, text=""):
        s = m.StageStatus()
        s.header.tick = last_tick
        s.header.sim_time_ns = int(round(last_tick * m.TICK_S * 1e9))
        s.stage = m.STAGES[stage]
        s.event = m.LIFECYCLE[event]
        s.pid = os.getpid()
        s.status = status
        s.steps = steps
        s.rejected = rejected
        s.layout_version = m.LAYOUT_VERSION
        set_text(s, text)
        lifecycle.publish(s)

    primary = Input(node, cfg, spec["primary"], m.RESUME_HISTORY)
    secondary = [Input(node, cfg, t, m.RESUME_HISTORY) for t in spec["secondary"]]
    outputs = [Output(node, cfg, t, instance, bells, lockstep) for t in spec["outputs"]]
    # commands and their answers, where the table gives the stage some
    cmd_in = ack_out = None
    commands_in = []
    if spec.get("commands"):
        if command is None:
            raise SystemExit(f"{stage}: the stage takes commands: give main() a `command`")
        cmd_in = Input(node, cfg, spec["commands"][0], m.RESUME_HISTORY)
        ack_out = Output(node, cfg, spec["commands"][1], instance, bells, lockstep)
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
        if last is not None:
            saved = {t: load_resume(resume_dir, stage, t) for t in spec["secondary"]}
            state = resumed(last, saved)
        else:
            state = fresh(config)
        done = last.header.tick if last is not None else None
    queue = []  # primary samples, in tick order
    joined = {t: [] for t in spec["secondary"]}
    announce("start", text=f"{sys.executable} {os.path.abspath(sys.argv[0])}")
    role = f", shadow of {shadow_of}" if shadow_of is not None else ""
    info(f"{stage} (python) started (instance {instance}, pipeline {pipeline}{role})")

    out_classes = [m.TOPICS[t] for t in spec["outputs"]]
    # the last outputs (a rejected primary sample's answer); a resumed instance's state output
    last_outs = None
    if last is not None:
        last_outs = (last,) + (None,) * (len(outputs) - 1)

    def valid(topic, x):
        nonlocal rejected
        bad = m.validate(x)
        if bad is None:
            return True
        rejected += 1
        if rejected & (rejected - 1) == 0:
            label, value = bad
            print(f"{stage} (python): rejected input on {topic}: field `{label}` has invalid "
                  f"value {value} ({rejected} so far)", file=sys.stderr, flush=True)
            announce("rejected_input", 0, f"{topic}: {label}")
        return False

    # real time: a short wait for the due sample of a secondary computed beside this stage
    # (runtime::DueWait, QUAD_DUE_WAIT_US: default 200 µs, 0: off), so that a step finds the
    # sample of its tick as lockstep's join does; after a wait that ran out, none until the
    # producer has sent something newer
    due_budget_s = int(os.environ.get("QUAD_DUE_WAIT_US", "200") or 200) * 1e-6
    gave_up = {}
    due_counts = [0, 0]  # waits begun, waits that ran out
    woke_at = [None]  # when this turn's wait returned (the first due wait's start)

    newest_in = {}  # the newest tick received of a secondary input (queued or stepped)

    def take(inp):
        q = joined[inp.topic]
        got = inp.take_all()
        push_all(q, got)
        if got:
            newest_in[inp.topic] = max(newest_in.get(inp.topic, -1),
                                       max(x.header.tick for x in got))

    def due_wait(inp, k):
        q = joined[inp.topic]

        def has():
            return any(x.header.tick >= k for x in q)

        if inp.topic in gave_up:
            take(inp)
            if not has() and newest_in.get(inp.topic, -1) <= gave_up[inp.topic]:
                return  # nothing newer since the last wait ran out
            del gave_up[inp.topic]
        if has():
            return
        due_counts[0] += 1
        slot = [topic_slot(inp.topic)]
        # (the budget counts from this turn's wake-up, the moment a Rust shell starts its wait
        # within a few µs of: a Python instance, tens of µs slower to get here, then joins the
        # height a Rust one joins, and a swap between them stays in step)
        start = woke_at[0] if woke_at[0] is not None else time.monotonic()
        woke_at[0] = None
        until = start + due_budget_s
        while True:
            since = bells.snapshot(slot) if bells is not None else None
            take(inp)
            if has():
                return
            now = time.monotonic()
            if now >= until:
                gave_up[inp.topic] = newest_in.get(inp.topic, -1)
                due_counts[1] += 1
                return
            if bells is not None:
                bells.wait_since(slot, since, until - now)
            else:
                time.sleep(0)

    def due(topic, k):
        divider = m.QOS[topic][0]
        return divider != 0 and k % divider == 0

    def send(port, msg):
        if held is not None:
            held.append((port, msg))
            del held[: max(0, len(held) - 64 * len(outputs))]
        elif live_from is None or msg.header.tick >= live_from:
            port.publish(msg)

    # what wakes this stage (runtime::Runtime::run_phase): the primary (in lockstep its
    # due-tick bell, if the runtime has one for it and the state output), a secondary computed
    # beside it (one computed before it never completes a step), the lifecycle topic, and as a
    # shadow the old instance's output
    def beside(t):
        return any(s["primary"] == spec["primary"] and t in s["outputs"] for s in m.STACK.values())

    first = topic_slot(spec["primary"])
    d = due_slot(spec["primary"]) if lockstep else None
    if d is not None and d[1] == spec["outputs"][0]:
        first = d[0]
    sleep_max = min(IDLE_S, BELL_SLEEP_MAX_S[lockstep])

    def wake_set():
        """The bells (or the WaitSet) of the inputs that wake this stage now."""
        triggers = [primary] + [i for i in secondary if beside(i.topic)] + [life]
        slots = [first] + [topic_slot(i.topic) for i in triggers[1:]]
        if watch is not None:
            triggers.append(watch)
            slots.append(topic_slot(watch.topic))
        if bells is not None:
            return slots, None, []
        waitset = (
            iox2.WaitSetBuilder.new()
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
            .create(iox2.ServiceType.Ipc)
        )
        return slots, waitset, [waitset.attach_notification(i.listener) for i in triggers]

    slots, waitset, guards = wake_set()
    if bells is not None:
        bells.register(slots)
    mode = "futex doorbells" if bells is not None else "iceoryx2 events"
    info(f"{stage} (python): waking on {mode}")
    since = None  # the bells' counts before the last drain

    try:
        while not stop:
            if bells is not None:
                if since is not None:
                    bells.wait_since(slots, since, sleep_max)
                since = bells.snapshot(slots)
            elif since is not None:
                try:
                    waitset.wait_and_process_with_timeout(iox2.Duration.from_secs_f64(IDLE_S))
                except Exception as e:  # SIGTERM/SIGINT interrupt the wait: the loop ends
                    if "Interrupt" not in repr(e) and "Interrupt" not in str(e):
                        raise
                    continue
            else:
                since = True
            if stop:
                break
            woke_at[0] = time.monotonic()
            for inp in secondary + [primary, life] + ([watch] if watch else []):
                inp.listener.try_wait()
            got = primary.take_all()
            queue.extend(got)
            if cmd_in is not None:
                commands_in.extend(cmd_in.take_all())
            for inp in secondary:
                take(inp)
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
                    for q in joined.values():
                        q.sort(key=lambda s: s.header.tick)
                    pick = [x for x in seen if can_start(x.header.tick, queue, joined)]
                    if not pick:
                        continue
                    last = pick[-1]
                    state = resumed(last, newest_upto(joined, last.header.tick))
                    done = last.header.tick
                    last_outs = (last,) + (None,) * (len(outputs) - 1)
                    seen = [x for x in seen if x.header.tick > done]
            if done is not None:
                # (and the secondary samples up to it: in real time a join takes the newest up
                # to the tick, and one left from the topic's history would be applied again)
                queue = [p for p in queue if p.header.tick > done]
                for t in joined:
                    joined[t] = [x for x in joined[t] if x.header.tick > done]
            while queue:
                k = queue[0].header.tick
                if done is not None and k <= done:
                    queue.pop(0)  # a repeat of a tick stepped (runtime::Pending drops it)
                    continue
                if not lockstep and due_budget_s > 0:
                    for inp in secondary:
                        if beside(inp.topic) and due(inp.topic, k):
                            due_wait(inp, k)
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
                # the commands due by this tick, in the order they were sent
                if commands_in:
                    due_now = [c for c in commands_in if c.apply_tick <= k]
                    commands_in = [c for c in commands_in if c.apply_tick > k]
                    for c in due_now:
                        a = command(state, c, k)
                        if a is not None and held is None:
                            ack_out.publish(a)
                # secondary samples that fail validation count as absent
                for t, x in samples.items():
                    if x is not None and not valid(t, x):
                        samples[t] = None
                if valid(spec["primary"], p):
                    outs = step(state, p, samples)
                elif reject is not None:
                    outs = reject(state, p, samples)
                else:
                    outs = held_outputs(last_outs, p.header, out_classes)
                if outs is None:
                    outs = ()
                if outs:
                    last_outs = outs
                if held is None and events is not None and outs:
                    for ev, status, text in events(state, outs):
                        info(f"{stage} (python): {text} (tick {k})")
                        announce(ev, status, text)
                if held is not None and outs:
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
                            if compared - identical == 1:  # the first difference
                                info(f"{stage} (python): shadow output of tick {a.header.tick} "
                                     f"differs from the old instance's in {differing(a, b)}")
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
                        # (our own output no longer wakes us)
                        watch = None
                        guards = None
                        if bells is not None:
                            bells.register(slots, -1)
                        slots, waitset, guards = wake_set()
                        if bells is not None:
                            bells.register(slots)
                        since = None  # a turn without a wait: the new set's counts first
                        break
            if not got:
                for o in outputs:
                    o.refresh()
    except Exception as e:
        announce("exit", 1, f"{type(e).__name__}: {e}"[:63])
        raise
    finally:
        if bells is not None:
            bells.register(slots, -1)
    announce("exit")
    if not lockstep and any(beside(t) for t in spec["secondary"]):
        info(f"{stage} (python): waited for a due secondary input {due_counts[0]} times "
             f"({due_counts[1]} ran out)")
    info(f"{stage} (python) exits after {steps} steps")
