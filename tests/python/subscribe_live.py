"""Reads one topic of a running pipeline with iceoryx2's Python bindings and the generated
message classes (python/quadstack), zero-copy.

Usage: subscribe_live.py PYTHON_DIR PIPELINE IOX_ROOT TOPIC SECONDS
Prints JSON: samples received, first and last tick, whether every tick rose, and whether
every float field was finite. Exits non-zero when the service cannot be opened.
"""

import ctypes
import json
import math
import sys
import time

sys.path.insert(0, sys.argv[1])
import iceoryx2 as iox2  # noqa: E402
from quadstack import TOPICS  # noqa: E402

pipeline, root, topic, seconds = sys.argv[2], sys.argv[3], sys.argv[4], float(sys.argv[5])
cls = TOPICS[topic]

# the pipeline's domain, as the runtime's domain_config sets it: prefix `<pipeline>_`, root
config = iox2.config.default()
config.global_cfg.prefix = iox2.FileName.new(pipeline + "_")
config.global_cfg.root_path = iox2.Path.new(root if root.endswith("/") else root + "/")
node = iox2.NodeBuilder.new().config(config).create(iox2.ServiceType.Ipc)
service = node.service_builder(iox2.ServiceName.new(topic)).publish_subscribe(cls).open()
subscriber = service.subscriber_builder().create()


def floats(v):
    """Every float of a ctypes value, nested structures and arrays included."""
    if isinstance(v, float):
        yield v
    elif isinstance(v, ctypes.Structure):
        for name, _ in v._fields_:
            yield from floats(getattr(v, name))
    elif isinstance(v, ctypes.Array):
        for x in v:
            yield from floats(x)


n, first, last, rising, finite = 0, None, None, True, True
end = time.monotonic() + seconds
while time.monotonic() < end:
    sample = subscriber.receive()
    if sample is None:
        time.sleep(0.001)
        continue
    msg = sample.payload().contents
    tick = msg.header.tick
    if last is not None and tick <= last:
        rising = False
    first = tick if first is None else first
    last = tick
    finite = finite and all(math.isfinite(x) for x in floats(msg))
    n += 1
print(json.dumps({"type_name": cls.type_name(), "samples": n, "first_tick": first,
                  "last_tick": last, "rising": rising, "finite": finite}))
