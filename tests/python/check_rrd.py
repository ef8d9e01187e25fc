#!/usr/bin/env python3
"""Checks a Rerun .rrd recording with the real reader (rerun-sdk's `rerun.experimental.RrdReader`).

    check_rrd.py RRD [--expect-entity PATH[:MIN_ROWS[:LO:HI]]]... [--expect-timeline NAME[:KIND]]...
                     [--verify] [--allow-truncated | --streamed] [--report FILE] [--quiet]

* Every `--expect-entity` must exist with at least MIN_ROWS rows (default 1); with LO:HI every
  scalar value (`Scalars:scalars`) of that entity must be finite and within [LO, HI].
  `PATH[NAME]` / `PATH[INDEX]` restricts the range check to one series of a multi-value Scalars
  entity (NAME from its `SeriesLines:names`), e.g. `/topics/attitude/euler[roll]:1000:-0.5:0.5`.
  Examples: `/topics/attitude/euler/roll:1000:-0.5:0.5`, `/world/vehicle:100`, `/world/room`.
* Every `--expect-timeline NAME[:KIND]` (KIND: sequence | duration | timestamp) must exist in the
  recording with that kind, and every expected entity with temporal data must carry it.
* `--verify` also runs `rerun rrd verify RRD` (with `--check-footers false` under
  `--allow-truncated`).
* A file without footer/manifest (recorder killed) fails unless `--allow-truncated`; the readable
  chunks are still counted.
* `--streamed`: the file is a live recording, written without footer by design (the footer's
  chunk manifest would grow the recorder's memory for the whole run); a footer must be absent,
  and `rerun rrd verify` runs with `--check-footers false`. (`flightctl convert` writes a file
  with footer from the MCAP; so does `rerun rrd optimize`.)

stdout: one JSON object `{entity: {rows, min, max, ...}}` for all entities (min/max are null for
entities without scalars; `series` lists per-series count/min/max for multi-value entities). Human-readable notes and failures go to stderr.
Exit code: 0 ok, 1 check failed, 2 bad usage / unreadable input.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path

try:
    import numpy as np
    import pyarrow as pa
    from rerun.experimental import RrdReader
except ImportError as e:  # pragma: no cover - environment problem
    sys.exit(
        f"check_rrd: cannot import {e.name!r} ({e}). Run scripts/setup-python.sh and use "
        "\"$QUAD_VENV/bin/python\" (default target/py-venv/bin/python)."
    )

ROW_ID = "rerun.controls.RowId"
SCALAR_COMPONENT_TYPE = "rerun.components.Scalar"


def note(msg: str) -> None:
    print(f"check_rrd: {msg}", file=sys.stderr)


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
    sys.exit("check_rrd: the `rerun` CLI was not found (run scripts/setup-python.sh)")


@dataclass
class EntitySpec:
    path: str
    min_rows: int = 1
    lo: float | None = None
    hi: float | None = None
    series: str | None = None  # PATH[NAME] / PATH[INDEX]: one series of a multi-value Scalars entity

    @property
    def label(self) -> str:
        return self.path + (f"[{self.series}]" if self.series is not None else "")


def normalize_entity(path: str) -> str:
    return path if path.startswith("/") else "/" + path


def parse_entity_spec(text: str) -> EntitySpec:
    series = None
    head, sep, rest = text.partition("[")
    if sep:
        series, sep2, rest = rest.partition("]")
        if not sep2 or not series or (rest and not rest.startswith(":")):
            raise argparse.ArgumentTypeError(f"expected PATH[SERIES][:MIN_ROWS[:LO:HI]], got {text!r}")
        text = head + rest
    parts = text.split(":")
    if not parts[0] or len(parts) not in (1, 2, 4):
        raise argparse.ArgumentTypeError(f"expected PATH[:MIN_ROWS[:LO:HI]], got {text!r}")
    spec = EntitySpec(normalize_entity(parts[0]), series=series)
    try:
        if len(parts) >= 2 and parts[1] != "":
            spec.min_rows = int(parts[1])
        if len(parts) == 4:
            spec.lo, spec.hi = float(parts[2]), float(parts[3])
    except ValueError:
        raise argparse.ArgumentTypeError(f"bad number in {text!r} (PATH[:MIN_ROWS[:LO:HI]])")
    if spec.lo is not None and spec.hi is not None and spec.lo > spec.hi:
        raise argparse.ArgumentTypeError(f"LO > HI in {text!r}")
    return spec


TIMELINE_KINDS = ("sequence", "duration", "timestamp")


def parse_timeline_spec(text: str) -> tuple[str, str | None]:
    name, _, kind = text.partition(":")
    if not name or (kind and kind not in TIMELINE_KINDS):
        raise argparse.ArgumentTypeError(f"expected NAME[:{'|'.join(TIMELINE_KINDS)}], got {text!r}")
    return name, kind or None


def timeline_kind(t: pa.DataType) -> str:
    if pa.types.is_duration(t):
        return "duration"
    if pa.types.is_timestamp(t):
        return "timestamp"
    return "sequence"


def index_range(arr: pa.Array, kind: str) -> tuple:
    """(min, max) of a timeline column: seconds for durations, ns for timestamps, ints for sequences."""
    import pyarrow.compute as pc

    if kind in ("duration", "timestamp"):
        unit = arr.type.unit
        arr = arr.cast(pa.duration(unit) if kind == "duration" else pa.timestamp(unit)).cast(pa.int64())
        scale = {"s": 10**9, "ms": 10**6, "us": 10**3, "ns": 1}[unit]
    else:
        scale = 1
    mm = pc.min_max(arr).as_py()
    if mm["min"] is None:
        return None, None
    lo, hi = int(mm["min"]) * scale, int(mm["max"]) * scale
    if kind == "duration":
        return lo / 1e9, hi / 1e9
    return lo, hi


@dataclass
class EntityStats:
    rows: int = 0
    static_rows: int = 0
    chunks: int = 0
    components: set = field(default_factory=set)
    archetypes: set = field(default_factory=set)
    timelines: dict = field(default_factory=dict)  # name -> {kind, min, max, rows}
    scalar_count: int = 0
    nonfinite: int = 0
    vmin: float = math.inf
    vmax: float = -math.inf
    series: dict = field(default_factory=dict)  # instance index -> [count, nonfinite, min, max]
    series_names: list = field(default_factory=list)  # from SeriesLines:names / SeriesPoints:names

    def add_series(self, pos: np.ndarray, vals: np.ndarray) -> None:
        for i in np.unique(pos):
            v = vals[pos == i]
            f = v[np.isfinite(v)]
            s = self.series.setdefault(int(i), [0, 0, math.inf, -math.inf])
            s[0] += int(v.size)
            s[1] += int(v.size - f.size)
            if f.size:
                s[2], s[3] = min(s[2], float(f.min())), max(s[3], float(f.max()))

    def series_index(self, sel: str) -> int | None:
        if sel in self.series_names:
            return self.series_names.index(sel)
        if sel.lstrip("-").isdigit():
            return int(sel)
        return None

    def series_json(self) -> list:
        if len(self.series) <= 1 and not self.series_names:
            return []
        out = []
        for i in sorted(self.series):
            c, nf, lo, hi = self.series[i]
            out.append({"index": i, "name": self.series_names[i] if i < len(self.series_names) else None,
                        "count": c, "nonfinite": nf,
                        "min": lo if math.isfinite(lo) else None, "max": hi if math.isfinite(hi) else None})
        return out

    def to_json(self) -> dict:
        has = self.scalar_count > 0
        return {
            "rows": self.rows,
            "temporal_rows": self.rows - self.static_rows,
            "min": (self.vmin if math.isfinite(self.vmin) else None) if has else None,
            "max": (self.vmax if math.isfinite(self.vmax) else None) if has else None,
            "scalars": self.scalar_count,
            "nonfinite": self.nonfinite,
            "static_rows": self.static_rows,
            "chunks": self.chunks,
            "archetypes": sorted(self.archetypes),
            "components": sorted(self.components),
            "timelines": {k: self.timelines[k] for k in sorted(self.timelines)},
            "series": self.series_json(),
        }


def field_meta(f: pa.Field) -> dict:
    return {k.decode(): v.decode() for k, v in (f.metadata or {}).items()}


def scalar_values(col: pa.Array) -> tuple[np.ndarray, np.ndarray | None]:
    """Flattens `Scalars:scalars` (a `list<double>` per row, one item per series) into
    (values, position of each value in its row's list, i.e. the series index)."""
    import pyarrow.compute as pc

    pos = None
    if pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
        flat = col.flatten()
        parents = pc.list_parent_indices(col).to_numpy(zero_copy_only=False)
        offsets = col.offsets.to_numpy(zero_copy_only=False)
        if len(parents) == len(flat):
            pos = np.arange(len(flat)) + offsets[0] - offsets[parents]
        arr = flat
    else:
        arr = col
    vals = np.asarray(arr.to_numpy(zero_copy_only=False), dtype=np.float64)  # nulls -> NaN
    if arr.null_count:
        keep = ~np.asarray(arr.is_null().to_numpy(zero_copy_only=False))
        vals, pos = vals[keep], (pos[keep] if pos is not None else None)
    return vals, pos


def scan(path: Path) -> tuple[dict[str, EntityStats], dict]:
    info: dict = {}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        reader = RrdReader(path)
    info["warnings"] = [str(w.message) for w in caught]
    recordings = reader.recordings()
    info["recordings"] = [
        {"application_id": r.application_id, "recording_id": r.recording_id} for r in recordings
    ]
    info["blueprints"] = len(reader.blueprints())
    if not recordings:
        raise RuntimeError("the file holds no recording store")
    try:
        reader.store()  # needs the footer/manifest a cleanly closed recording writes
        info["footer"] = True
    except Exception as e:  # noqa: BLE001 - RuntimeError("Legacy RRD without footer ...")
        info["footer"] = False
        info["footer_error"] = str(e)

    entities: dict[str, EntityStats] = {}
    for chunk in reader.stream():
        st = entities.setdefault(chunk.entity_path, EntityStats())
        st.chunks += 1
        st.rows += chunk.num_rows
        if chunk.is_static:
            st.static_rows += chunk.num_rows
        rb = chunk.to_record_batch()
        for i, f in enumerate(rb.schema):
            meta = field_meta(f)
            kind = meta.get("rerun:kind")
            if f.name == ROW_ID or kind == "control":
                continue
            col = rb.column(i)
            if kind == "index":
                name = meta.get("rerun:index_name", f.name)
                k = timeline_kind(f.type)
                t = st.timelines.setdefault(name, {"kind": k, "min": None, "max": None, "rows": 0})
                t["rows"] += chunk.num_rows
                lo, hi = index_range(col, k)
                if lo is not None:
                    t["min"] = lo if t["min"] is None else min(t["min"], lo)
                    t["max"] = hi if t["max"] is None else max(t["max"], hi)
                continue
            st.components.add(meta.get("rerun:component", f.name))
            if meta.get("rerun:archetype"):
                st.archetypes.add(meta["rerun:archetype"].removeprefix("rerun.archetypes."))
            if meta.get("rerun:component", "").endswith(":names") and meta.get("rerun:archetype", "").startswith(
                    "rerun.archetypes.Series"):
                names = [n for n in (col.to_pylist() or []) if n]
                if names:
                    st.series_names = [str(x) for x in names[-1]]
            if meta.get("rerun:component_type") == SCALAR_COMPONENT_TYPE:
                vals, pos = scalar_values(col)
                if pos is not None:
                    st.add_series(pos, vals)
                finite = vals[np.isfinite(vals)]
                st.scalar_count += int(vals.size)
                st.nonfinite += int(vals.size - finite.size)
                if finite.size:
                    st.vmin = min(st.vmin, float(finite.min()))
                    st.vmax = max(st.vmax, float(finite.max()))
    return entities, info


def run_verify(path: Path, allow_truncated: bool) -> tuple[bool, str]:
    cmd = [find_rerun_cli(), "rrd", "verify"]
    if allow_truncated:
        cmd += ["--check-footers", "false"]
    cmd.append(str(path))
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    out = (p.stdout + p.stderr).strip()
    return p.returncode == 0, f"$ {' '.join(cmd)}\n{out}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("rrd", type=Path)
    ap.add_argument("--expect-entity", action="append", default=[], type=parse_entity_spec, metavar="PATH[[SERIES]][:MIN_ROWS[:LO:HI]]")
    ap.add_argument("--expect-timeline", action="append", default=[], type=parse_timeline_spec, metavar="NAME[:KIND]")
    ap.add_argument("--verify", action="store_true", help="also run `rerun rrd verify`")
    ap.add_argument("--allow-truncated", action="store_true", help="accept a file without footer (killed recorder)")
    ap.add_argument("--streamed", action="store_true", help="a live recording: no footer by design")
    ap.add_argument("--report", type=Path, help="write a full JSON report (summary + file info) here")
    ap.add_argument("--quiet", action="store_true", help="do not print the JSON summary")
    args = ap.parse_args(argv)

    if not args.rrd.is_file():
        note(f"FAIL: {args.rrd} does not exist")
        return 2
    try:
        entities, info = scan(args.rrd)
    except Exception as e:  # noqa: BLE001
        note(f"FAIL: cannot read {args.rrd} with RrdReader: {type(e).__name__}: {e}")
        return 2

    failures: list[str] = []
    if args.streamed and info["footer"]:
        failures.append("--streamed: the file has a footer (the live recorder writes none)")
    elif args.streamed:
        note(f"note: no footer (live recording, by design); {sum(s.rows for s in entities.values())} rows")
    elif not info["footer"]:
        msg = f"no RRD footer/manifest (recording not closed cleanly?): {info.get('footer_error', '')}"
        if args.allow_truncated:
            note(f"note: {msg}; {sum(s.rows for s in entities.values())} rows readable")
        else:
            failures.append(msg + " (use --allow-truncated to accept)")
    if len(info["recordings"]) > 1:
        note(f"note: {len(info['recordings'])} recordings in the file; only the first is checked")

    for spec in args.expect_entity:
        st = entities.get(spec.path)
        if st is None:
            hint = ""
            parent, _, leaf = spec.path.rpartition("/")
            if spec.series is None and parent in entities and leaf in entities[parent].series_names:
                hint = f" (it is a series of {parent}: use {parent}[{leaf}])"
            else:
                close = [e for e in entities if e.startswith(spec.path) or spec.path.startswith(e)]
                if close:
                    hint = f" (related: {', '.join(sorted(close)[:5])})"
            failures.append(f"{spec.label}: entity missing{hint}")
            continue
        if st.rows < spec.min_rows:
            failures.append(f"{spec.label}: {st.rows} rows < expected {spec.min_rows}")
        count, nonfinite, vmin, vmax = st.scalar_count, st.nonfinite, st.vmin, st.vmax
        if spec.series is not None:
            idx = st.series_index(spec.series)
            if idx is None or idx not in st.series:
                failures.append(f"{spec.label}: no series {spec.series!r} (names: {st.series_names or 'none'}, "
                                f"indices: {sorted(st.series) or 'none'})")
                continue
            count, nonfinite, vmin, vmax = st.series[idx]
        if spec.lo is not None:
            if count == 0:
                failures.append(f"{spec.label}: range [{spec.lo}, {spec.hi}] given but the entity has no scalar values (components: {', '.join(sorted(st.components))})")
            else:
                if nonfinite:
                    failures.append(f"{spec.label}: {nonfinite} non-finite scalar values")
                if vmin < spec.lo or vmax > spec.hi:
                    failures.append(f"{spec.label}: scalar values span [{vmin:.6g}, {vmax:.6g}], outside [{spec.lo:g}, {spec.hi:g}]")

    for name, kind in args.expect_timeline:
        seen = {e: st.timelines[name] for e, st in entities.items() if name in st.timelines}
        if not seen:
            failures.append(f"timeline {name!r} missing from the recording")
            continue
        kinds = {t["kind"] for t in seen.values()}
        if kind and kinds != {kind}:
            failures.append(f"timeline {name!r} is {'/'.join(sorted(kinds))}, expected {kind}")
        for spec in args.expect_entity:
            st = entities.get(spec.path)
            if not st or st.rows == st.static_rows:
                continue
            missing = (st.rows - st.static_rows) - st.timelines.get(name, {}).get("rows", 0)
            if missing > 0:
                failures.append(f"{spec.path}: {missing} temporal row(s) without timeline {name!r} "
                                f"(timelines: {', '.join(sorted(st.timelines)) or 'none'})")

    verify_ok = None
    if args.verify:
        verify_ok, out = run_verify(args.rrd, args.allow_truncated or args.streamed)
        note(out.replace("\n", "\n    "))
        if not verify_ok:
            failures.append("`rerun rrd verify` failed (output above)")

    summary = {e: entities[e].to_json() for e in sorted(entities)}
    if not args.quiet:
        print(json.dumps(summary, indent=2))
    if args.report:
        report = dict(info, file=str(args.rrd), verify_ok=verify_ok, failures=failures, entities=summary)
        args.report.write_text(json.dumps(report, indent=2))

    if failures:
        for f in failures:
            note(f"FAIL: {f}")
        note(f"{len(failures)} check(s) failed for {args.rrd}")
        return 1
    note(f"OK: {args.rrd}: {len(entities)} entities, {sum(s.rows for s in entities.values())} rows, "
         f"{len(args.expect_entity)} expected entities present"
         + (", verified" if args.verify else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
