"""Compares the generated ctypes classes of python/quadstack with the Rust layout.

Usage: check_layout.py PYTHON_DIR LAYOUT_JSON
Prints a JSON summary; exits non-zero, naming every difference, when a class differs from its
Rust struct in size, alignment, a field's name or offset, its type name or its topic.
"""

import ctypes
import json
import sys

sys.path.insert(0, sys.argv[1])
import quadstack  # noqa: E402
from quadstack import messages  # noqa: E402

with open(sys.argv[2]) as f:
    layout = json.load(f)

errors = []
if quadstack.LAYOUT_VERSION != layout["layout_version"]:
    errors.append(f"LAYOUT_VERSION {quadstack.LAYOUT_VERSION} vs {layout['layout_version']}")
checked = 0
for m in layout["messages"]:
    cls = getattr(messages, m["class"], None)
    if cls is None:
        errors.append(f"{m['class']}: no class")
        continue
    name = m["class"]
    if ctypes.sizeof(cls) != m["size"]:
        errors.append(f"{name}: size {ctypes.sizeof(cls)} vs {m['size']}")
    if ctypes.alignment(cls) != m["align"]:
        errors.append(f"{name}: alignment {ctypes.alignment(cls)} vs {m['align']}")
    py_fields = [f[0] for f in cls._fields_]
    rust_fields = [f["name"] for f in m["fields"]]
    if py_fields != rust_fields:
        errors.append(f"{name}: fields {py_fields} vs {rust_fields}")
    for f in m["fields"]:
        d = getattr(cls, f["name"], None)
        if d is None or d.offset != f["offset"]:
            errors.append(f"{name}.{f['name']}: offset {getattr(d, 'offset', None)} vs {f['offset']}")
    if cls.type_name() != m["type_name"]:
        errors.append(f"{name}: type_name {cls.type_name()} vs {m['type_name']}")
    if quadstack.TOPICS.get(m["topic"]) is not cls:
        errors.append(f"{name}: TOPICS[{m['topic']}] is {quadstack.TOPICS.get(m['topic'])}")
    checked += 1
extra = set(quadstack.TOPICS) - {m["topic"] for m in layout["messages"]}
if extra:
    errors.append(f"topics without a Rust message: {sorted(extra)}")
if errors:
    print("\n".join(errors), file=sys.stderr)
    sys.exit(1)
print(json.dumps({"checked": checked}))
