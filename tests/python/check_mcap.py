#!/usr/bin/env python3
"""Checks an MCAP recording (ros2msg schemas, cdr messages) with the official readers.

    check_mcap.py MCAP [--expect-count TOPIC=N | TOPIC>=N]... [--allow-truncated]
                       [--rerun-convert] [--convert-timeline-type timestamp|duration]
                       [--strict-cdr] [--report FILE] [--quiet]

Reads with `mcap.reader.make_reader` (the seeking, summary-indexed reader) and decodes EVERY
message of every channel with `mcap_ros2.decoder.DecoderFactory` (the same decoder lookup that
`McapReader.iter_decoded_messages` does, done per message here so that one bad message is
reported instead of ending the iteration). Checks:

* every channel is `cdr` with a `ros2msg` schema, and every message decodes;
* every decoded message carries every top-level field of its schema;
* log_time is non-decreasing per channel, in file order;
* per-channel counts agree with the summary's Statistics record (when there is one);
* `--expect-count TOPIC=N` (exact) or `TOPIC>=N` (at least);
* re-encoding each decoded message with mcap_ros2's CDR encoder gives back the same bytes
  (reported as `reencode_mismatches`; a failure only with `--strict-cdr`).

`--allow-truncated`: a file without footer/summary (writer killed) is read linearly with the
non-seeking `mcap.reader.NonSeekingReader`; records cut off by the end of the file are dropped
and the number of readable messages is reported. Without the flag such a file fails.

`--rerun-convert`: also runs `rerun mcap convert MCAP -o TMP.rrd` (plus `--recover` under
`--allow-truncated`) and checks the result with `rerun.experimental.RrdReader`: at least one
topic entity has typed numeric data (`Scalars:scalars`, or a ros2-reflection struct column
`<pkg>.msg.<Type>:message` with numeric fields), and every tf2_msgs/msg/TFMessage channel's
entity (= its topic) has Transform3D components.

stdout: one JSON object `{topic: {count, schema, fields: [...], first: {...}, ...}}`.
Metadata records, truncation and conversion results are listed on stderr (and in --report).
Exit code: 0 ok, 1 check failed, 2 bad usage / unreadable input.
"""

from __future__ import annotations

import argparse
import array
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

try:
    from mcap.exceptions import InvalidMagic, McapError
    from mcap.reader import NonSeekingReader, make_reader
    from mcap_ros2.decoder import DecoderFactory
except ImportError as e:  # pragma: no cover - environment problem
    sys.exit(
        f"check_mcap: cannot import {e.name!r} ({e}). Run scripts/setup-python.sh and use "
        "\"$QUAD_VENV/bin/python\" (default target/py-venv/bin/python)."
    )

TF_SCHEMA = "tf2_msgs/msg/TFMessage"


def note(msg: str) -> None:
    print(f"check_mcap: {msg}", file=sys.stderr)


# --------------------------------------------------------------------------------------------
# Schema helpers


def schema_fields(schema_name: str, schema_text: str) -> list[tuple[str, str]]:
    """(name, type) of the top-level fields of a ros2msg schema, constants excluded."""
    try:  # the decoder's own parser (vendored rosidl_adapter), exactly what decoding uses
        from mcap_ros2._dynamic import _for_each_msgdef

        found: list = []
        _for_each_msgdef(schema_name, schema_text, lambda _n, _s, d: found.append(d))
        if found:
            return [(f.name, str(f.type)) for f in found[0].fields]
    except Exception:  # noqa: BLE001 - fall back to a plain parse below
        pass
    main = re.split(r"^={3,}\s*$", schema_text, flags=re.MULTILINE)[0]
    out = []
    for line in main.splitlines():
        line = line.split("#", 1)[0].strip()
        parts = line.split(None, 2)
        if len(parts) < 2 or "=" in parts[1] or (len(parts) > 2 and parts[2].lstrip().startswith("=")):
            continue  # empty, or a constant `TYPE NAME=VALUE`
        out.append((parts[1], parts[0]))
    return out


def make_reencoder(schema_name: str, schema_text: str):
    try:
        from mcap_ros2._dynamic import serialize_dynamic

        return serialize_dynamic(schema_name, schema_text).get(schema_name)
    except Exception:  # noqa: BLE001 - the round-trip check is best effort
        return None


def to_jsonable(v: Any, depth: int = 0) -> Any:
    if depth > 12:
        return "..."
    if isinstance(v, float):
        return v if math.isfinite(v) else str(v)
    if isinstance(v, (bool, int, str)) or v is None:
        return v
    if isinstance(v, (bytes, bytearray)):
        return list(v[:64]) + (["..."] if len(v) > 64 else [])
    if isinstance(v, (list, tuple, array.array)):
        items = [to_jsonable(x, depth + 1) for x in list(v)[:64]]
        return items + (["..."] if len(v) > 64 else [])
    slots = getattr(type(v), "__slots__", None)
    if slots:
        return {s: to_jsonable(getattr(v, s), depth + 1) for s in slots}
    if hasattr(v, "__dict__"):
        return {k: to_jsonable(x, depth + 1) for k, x in vars(v).items()}
    return repr(v)


# --------------------------------------------------------------------------------------------
# Reading


class EofTrackingFile:
    """File wrapper noting when a read came back short, i.e. a record ran past the end."""

    def __init__(self, f):
        self._f = f
        self.hit_eof = False

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        if n is not None and n > 0 and len(data) < n:
            self.hit_eof = True
        return data

    def seekable(self) -> bool:
        return False


@dataclass
class TopicStats:
    topic: str
    schema: str = ""
    schema_encoding: str = ""
    message_encoding: str = ""
    channel_ids: list = field(default_factory=list)
    fields: list = field(default_factory=list)
    field_types: dict = field(default_factory=dict)
    count: int = 0
    decode_errors: int = 0
    first_decode_error: str = ""
    missing_fields: int = 0
    first_missing: str = ""
    reencode_mismatches: int = 0
    reencode_checked: int = 0
    time_regressions: int = 0
    first_regression: str = ""
    first_log_time: int | None = None
    last_log_time: int | None = None
    first: Any = None
    last: Any = None

    def to_json(self) -> dict:
        return {
            "count": self.count,
            "schema": self.schema,
            "fields": self.fields,
            "field_types": self.field_types,
            "first": self.first,
            "last": self.last,
            "channel_ids": self.channel_ids,
            "message_encoding": self.message_encoding,
            "schema_encoding": self.schema_encoding,
            "log_time": {"first": self.first_log_time, "last": self.last_log_time},
            "decode_errors": self.decode_errors,
            "missing_fields": self.missing_fields,
            "time_regressions": self.time_regressions,
            "reencode_checked": self.reencode_checked,
            "reencode_mismatches": self.reencode_mismatches,
        }


class Checker:
    def __init__(self) -> None:
        self.factory = DecoderFactory()
        self.topics: dict[str, TopicStats] = {}
        self.decoders: dict[int, Any] = {}
        self.encoders: dict[int, Any] = {}
        self.last_time: dict[int, int] = {}
        self.failures: list[str] = []

    def channel(self, schema, channel) -> TopicStats:
        st = self.topics.get(channel.topic)
        if st is None:
            st = self.topics[channel.topic] = TopicStats(channel.topic)
        if channel.id in st.channel_ids:
            return st
        st.channel_ids.append(channel.id)
        name = schema.name if schema else ""
        if st.schema and st.schema != name:
            self.failures.append(f"{channel.topic}: channels with different schemas ({st.schema}, {name})")
        st.schema, st.message_encoding = name, channel.message_encoding
        st.schema_encoding = schema.encoding if schema else ""
        if schema is None:
            self.decoders[channel.id] = None
            return st
        text = schema.data.decode("utf-8", errors="replace")
        fields = schema_fields(schema.name, text)
        st.fields = [n for n, _ in fields]
        st.field_types = {n: t for n, t in fields}
        try:
            self.decoders[channel.id] = self.factory.decoder_for(channel.message_encoding, schema)
        except Exception as e:  # noqa: BLE001 - schema parse failure
            self.decoders[channel.id] = None
            st.first_decode_error = f"schema {schema.name!r} does not parse: {e}"
        self.encoders[channel.id] = make_reencoder(schema.name, text)
        return st

    def message(self, schema, channel, message) -> None:
        st = self.channel(schema, channel)
        st.count += 1
        t = message.log_time
        prev = self.last_time.get(channel.id)
        if prev is not None and t < prev:
            st.time_regressions += 1
            if not st.first_regression:
                st.first_regression = f"message #{st.count} log_time {t} < previous {prev}"
        self.last_time[channel.id] = t
        if st.first_log_time is None:
            st.first_log_time = t
        st.last_log_time = t

        decoder = self.decoders.get(channel.id)
        if decoder is None:
            st.decode_errors += 1
            if not st.first_decode_error:
                st.first_decode_error = (
                    f"no decoder for message encoding {channel.message_encoding!r} / schema encoding "
                    f"{st.schema_encoding!r} (expected cdr + ros2msg)"
                )
            return
        try:
            decoded = decoder(message.data)
        except Exception as e:  # noqa: BLE001
            st.decode_errors += 1
            if not st.first_decode_error:
                st.first_decode_error = f"message #{st.count} ({len(message.data)} bytes): {type(e).__name__}: {e}"
            return
        missing = [f for f in st.fields if not hasattr(decoded, f)]
        if missing:
            st.missing_fields += 1
            if not st.first_missing:
                st.first_missing = f"message #{st.count} lacks {', '.join(missing)}"
        encoder = self.encoders.get(channel.id)
        if encoder is not None:
            st.reencode_checked += 1
            try:
                same = encoder(decoded) == bytes(message.data)
            except Exception:  # noqa: BLE001
                same = False
            if not same:
                st.reencode_mismatches += 1
        if st.first is None:
            st.first = to_jsonable(decoded)
        st.last = decoded  # converted at the end

    def finish(self) -> None:
        for st in self.topics.values():
            if st.last is not None and not isinstance(st.last, dict):
                st.last = to_jsonable(st.last)


def read_indexed(path: Path, chk: Checker) -> dict:
    """Normal path: summary-indexed seeking reader. Raises if the file has no usable footer."""
    info: dict = {"mode": "indexed"}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[chk.factory])
        header = reader.get_header()
        info["profile"], info["library"] = header.profile, header.library
        summary = reader.get_summary()  # raises on a missing/garbled footer
        if summary is None:
            raise McapError("the file has a footer but no summary section")
        info["summary"] = True
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            chk.message(schema, channel, message)
        info["metadata"] = [{"name": m.name, "metadata": dict(m.metadata)} for m in reader.iter_metadata()]
        info["attachments"] = len(summary.attachment_indexes)
        info["chunks"] = len(summary.chunk_indexes)
        stats = summary.statistics
        if stats is not None:
            info["statistics_message_count"] = stats.message_count
            for cid, n in stats.channel_message_counts.items():
                ch = summary.channels.get(cid)
                topic = ch.topic if ch else f"<channel {cid}>"
                if n and topic not in chk.topics:
                    chk.failures.append(f"{topic}: summary says {n} messages, none were read")
            for topic, st in chk.topics.items():
                want = sum(stats.channel_message_counts.get(cid, 0) for cid in st.channel_ids)
                if want != st.count:
                    chk.failures.append(f"{topic}: read {st.count} messages, summary Statistics says {want}")
        # channels registered but never written to
        for cid, ch in summary.channels.items():
            if ch.topic not in chk.topics:
                chk.channel(summary.schemas.get(ch.schema_id), ch)
    return info


def read_streaming(path: Path, chk: Checker) -> dict:
    """Tolerant path: linear, non-seeking read; stops at the first record cut off by EOF."""
    info: dict = {"mode": "streaming", "summary": False}
    dropped = 0
    with open(path, "rb") as raw:
        f = EofTrackingFile(raw)
        reader = NonSeekingReader(f, decoder_factories=[chk.factory])
        try:
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                if f.hit_eof:  # read while the file ran out: possibly a partial record
                    dropped += 1
                    continue
                chk.message(schema, channel, message)
            info["clean_end"] = True
        except Exception as e:  # noqa: BLE001 - EndOfFile, zstd/struct errors on a cut record
            info["clean_end"] = False
            info["stop_reason"] = f"{type(e).__name__}: {e}".strip().rstrip(":")
    info["dropped_partial_messages"] = dropped
    meta = []
    with open(path, "rb") as raw:
        try:
            for m in NonSeekingReader(EofTrackingFile(raw)).iter_metadata():
                meta.append({"name": m.name, "metadata": dict(m.metadata)})
        except Exception:  # noqa: BLE001 - truncated tail
            pass
    info["metadata"] = meta
    return info


# --------------------------------------------------------------------------------------------
# rerun mcap convert


def find_rerun_cli() -> str:
    explicit = os.environ.get("QUAD_RERUN")
    if explicit:
        return explicit
    beside = Path(sys.executable).with_name("rerun")
    if beside.exists():
        return str(beside)
    found = shutil.which("rerun")
    if found:
        return found
    sys.exit("check_mcap: the `rerun` CLI was not found (run scripts/setup-python.sh)")


def numeric_struct_fields(t) -> list[str]:
    """Top-level numeric fields of a (list of) struct arrow type, e.g. ros2 reflection columns."""
    import pyarrow as pa

    while pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t):
        t = t.value_type
    if not pa.types.is_struct(t):
        return []
    return [t.field(i).name for i in range(t.num_fields)
            if pa.types.is_integer(t.field(i).type) or pa.types.is_floating(t.field(i).type)]


def check_rerun_convert(path: Path, chk: Checker, recover: bool, timeline_type: str,
                        chunk_count: int | None) -> dict:
    from rerun.experimental import RrdReader

    out: dict = {}
    with tempfile.TemporaryDirectory(prefix="check_mcap_") as tmp:
        rrd = Path(tmp) / (path.stem + ".rrd")
        cmd = [find_rerun_cli(), "mcap", "convert", str(path), "-o", str(rrd), "--timeline-type", timeline_type]
        if recover:
            cmd.append("--recover")
        out["command"] = " ".join(cmd)
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
        if p.returncode != 0 or not rrd.exists():
            chk.failures.append(f"`{out['command']}` failed (exit {p.returncode}):\n{(p.stdout + p.stderr).strip()}")
            return out
        entities: dict[str, dict] = {}
        try:
            chunks = list(RrdReader(rrd).stream())
        except Exception as e:  # noqa: BLE001 - e.g. "No recording store found in RRD file"
            chk.failures.append(f"rerun mcap convert wrote an unreadable/empty recording: {type(e).__name__}: {e}")
            return out
        for chunk in chunks:
            e = entities.setdefault(chunk.entity_path, {"rows": 0, "static_rows": 0, "components": {},
                                                        "timelines": set(), "transform_rows": 0})
            if any(n.startswith("Transform3D:") for n in chunk.to_record_batch().schema.names):
                e["transform_rows"] += chunk.num_rows
            if chunk.is_static:
                e["static_rows"] += chunk.num_rows
            else:
                e["rows"] += chunk.num_rows
                e["timelines"].update(chunk.timeline_names)
            rb = chunk.to_record_batch()
            for f in rb.schema:
                meta = {k.decode(): v.decode() for k, v in (f.metadata or {}).items()}
                if meta.get("rerun:kind") != "data":
                    continue
                e["components"][meta.get("rerun:component", f.name)] = {
                    "type": f.type,
                    "component_type": meta.get("rerun:component_type"),
                    "archetype": meta.get("rerun:archetype"),
                    "static": chunk.is_static,
                }

    out["entities"] = {}
    typed_topics, tf_ok, tf_channels = [], [], []
    for topic, st in sorted(chk.topics.items()):
        ent = topic if topic.startswith("/") else "/" + topic
        e = entities.get(ent)
        rep: dict = {"entity": ent, "found": e is not None}
        if e is not None:
            temporal = {c: d for c, d in e["components"].items() if not d["static"]}
            scalars = [c for c, d in temporal.items() if d["component_type"] == "rerun.components.Scalar"]
            structs = {c: numeric_struct_fields(d["type"]) for c, d in temporal.items() if c.endswith(":message")}
            rep.update(rows=e["rows"], timelines=sorted(e["timelines"]), components=sorted(temporal),
                       scalar_components=scalars, numeric_struct_fields={c: v for c, v in structs.items() if v})
            if st.count and e["rows"] != st.count and st.schema != TF_SCHEMA:
                rep["note"] = f"{e['rows']} rows for {st.count} MCAP messages"
            if e["rows"] and (scalars or any(structs.values())):
                typed_topics.append(topic)
            static = sorted(c for c, d in e["components"].items() if d["static"] and not c.startswith("Mcap"))
            if static:
                rep["static_components"] = static
            if st.schema == TF_SCHEMA:
                # one row per TransformStamped; a /tf_static channel becomes static Transform3D
                rep["transform3d_components"] = sorted(c for c in e["components"] if c.startswith("Transform3D:"))
                rep["transform3d_rows"] = e["transform_rows"]
                if e["transform_rows"]:
                    tf_ok.append(topic)
        if st.schema == TF_SCHEMA:
            tf_channels.append(topic)
        out["entities"][topic] = rep
    out["other_entities"] = sorted(set(entities) - {r["entity"] for r in out["entities"].values()})

    if not typed_topics:
        chk.failures.append("rerun mcap convert: no topic entity has typed numeric columns "
                            "(neither Scalars:scalars nor a numeric ros2 reflection struct)"
                            + (" - the MCAP has no chunks, and rerun's importer only reads messages from chunks"
                               if chunk_count == 0 else ""))
    if not tf_channels:
        chk.failures.append(f"rerun mcap convert: the MCAP has no {TF_SCHEMA} channel to check Transform3D on")
    for topic in tf_channels:
        if topic not in tf_ok:
            comps = out["entities"][topic].get("components", [])
            chk.failures.append(f"rerun mcap convert: {topic} ({TF_SCHEMA}) has no Transform3D rows "
                                f"(components: {comps}, static: {out['entities'][topic].get('static_components', [])})")
    out["typed_topics"], out["tf_topics"] = typed_topics, tf_ok
    return out


# --------------------------------------------------------------------------------------------


def parse_expect(text: str) -> tuple[str, str, int]:
    m = re.fullmatch(r"(.+?)(>=|=)(\d+)", text)
    if not m:
        raise argparse.ArgumentTypeError(f"expected TOPIC=N or TOPIC>=N, got {text!r}")
    return m.group(1), m.group(2), int(m.group(3))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mcap", type=Path)
    ap.add_argument("--expect-count", action="append", default=[], type=parse_expect, metavar="TOPIC=N")
    ap.add_argument("--allow-truncated", action="store_true", help="accept a file without footer/summary")
    ap.add_argument("--rerun-convert", action="store_true", help="also convert with `rerun mcap convert` and check")
    ap.add_argument("--convert-timeline-type", choices=("timestamp", "duration"), default="timestamp")
    ap.add_argument("--strict-cdr", action="store_true", help="fail when re-encoding a message gives other bytes")
    ap.add_argument("--report", type=Path, help="write a full JSON report here")
    ap.add_argument("--quiet", action="store_true", help="do not print the JSON summary")
    args = ap.parse_args(argv)

    if not args.mcap.is_file():
        note(f"FAIL: {args.mcap} does not exist")
        return 2
    chk = Checker()
    try:
        info = read_indexed(args.mcap, chk)
    except Exception as e:  # noqa: BLE001 - no footer / summary, or not an MCAP at all
        if isinstance(e, InvalidMagic):
            note(f"FAIL: {args.mcap}: not an MCAP file ({e})")
            return 2
        if not args.allow_truncated:
            note(f"FAIL: {args.mcap}: cannot read it as a complete MCAP ({type(e).__name__}: {e}); "
                 "a file without footer/summary (writer killed?) needs --allow-truncated")
            return 1
        note(f"note: no usable summary ({type(e).__name__}: {e}); reading linearly")
        chk = Checker()
        try:
            info = read_streaming(args.mcap, chk)
        except Exception as e2:  # noqa: BLE001
            note(f"FAIL: {args.mcap}: not readable even linearly: {type(e2).__name__}: {e2}")
            return 2
        if info.get("stop_reason", "").startswith("InvalidMagic"):
            note(f"FAIL: {args.mcap}: not an MCAP file ({info['stop_reason']})")
            return 2
        total = sum(s.count for s in chk.topics.values())
        note(f"truncated read: {total} messages readable, {info['dropped_partial_messages']} partial dropped, "
             f"stopped: {info.get('stop_reason', 'clean end')}")
    chk.finish()
    info["truncated"] = info["mode"] == "streaming"

    for topic, st in sorted(chk.topics.items()):
        if st.decode_errors:
            chk.failures.append(f"{topic}: {st.decode_errors}/{st.count} messages do not decode: {st.first_decode_error}")
        if st.missing_fields:
            chk.failures.append(f"{topic}: {st.missing_fields} decoded messages lack schema fields: {st.first_missing}")
        if st.time_regressions:
            chk.failures.append(f"{topic}: log_time decreases {st.time_regressions} time(s): {st.first_regression}")
        if st.reencode_mismatches:
            msg = (f"{topic}: {st.reencode_mismatches}/{st.reencode_checked} messages re-encode to different "
                   "CDR bytes (trailing bytes, padding or layout differ from the ros2msg schema)")
            if args.strict_cdr:
                chk.failures.append(msg)
            else:
                note(f"warning: {msg}")
    for topic, op, n in args.expect_count:
        got = chk.topics[topic].count if topic in chk.topics else None
        if got is None:
            chk.failures.append(f"{topic}: expected {op}{n} messages, topic missing (topics: {', '.join(sorted(chk.topics))})")
        elif (op == "=" and got != n) or (op == ">=" and got < n):
            chk.failures.append(f"{topic}: {got} messages, expected {op}{n}")

    for m in info.get("metadata", []):
        note(f"metadata {m['name']!r}: {json.dumps(m['metadata'], sort_keys=True)}")

    if args.rerun_convert:
        conv = check_rerun_convert(args.mcap, chk, recover=args.allow_truncated,
                                   timeline_type=args.convert_timeline_type, chunk_count=info.get("chunks"))
        info["rerun_convert"] = conv
        for topic, rep in conv.get("entities", {}).items():
            note(f"rerun: {topic} -> {rep['entity']}: " + (
                f"{rep['rows']} rows, timelines {rep['timelines']}, components {rep['components']}"
                + (f", static {rep['static_components']}" if rep.get("static_components") else "")
                + (f", {rep['transform3d_rows']} Transform3D rows" if "transform3d_rows" in rep else "")
                + (f" ({rep['note']})" if rep.get("note") else "") if rep["found"] else "no entity"))
        if conv.get("other_entities"):
            note(f"rerun: other entities: {conv['other_entities']}")

    summary = {t: chk.topics[t].to_json() for t in sorted(chk.topics)}
    if not args.quiet:
        print(json.dumps(summary, indent=2))
    if args.report:
        args.report.write_text(json.dumps(dict(info, file=str(args.mcap), failures=chk.failures, topics=summary), indent=2))

    total = sum(s.count for s in chk.topics.values())
    if chk.failures:
        for f in chk.failures:
            note(f"FAIL: {f}")
        note(f"{len(chk.failures)} check(s) failed for {args.mcap}")
        return 1
    note(f"OK: {args.mcap}: {len(chk.topics)} topics, {total} messages decoded ({info['mode']} read)"
         + (", rerun conversion checked" if args.rerun_convert else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
