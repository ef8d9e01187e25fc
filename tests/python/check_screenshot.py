#!/usr/bin/env python3
"""Checks a viewer screenshot PNG: exists, big enough, not blank.

    check_screenshot.py PNG [--min-size 640x400] [--min-colors 64] [--min-std 8]
                            [--max-dominant 0.97] [--from-rrd RRD [--window-size 1280x800]]

* the PNG exists and decodes, and is at least --min-size pixels (W x H);
* it has more than --min-colors distinct RGB colors;
* the standard deviation of its grey levels (0..255) is above --min-std;
* no single color covers more than --max-dominant of the pixels;
* the viewer's view area (--viewport-region, fractions x0,y0,x1,y1 of the image; the default is
  the area between the left panel, the right selection panel and the bottom timeline of the
  default layout) is not one flat color either: an empty viewport (a recording with no
  visualizable data, e.g. only ros2 reflection structs) leaves the UI chrome, which alone passes
  the checks above. `--no-viewport-check` turns this off.

`--from-rrd RRD` first takes the screenshot with the real viewer, headless:
    rerun RRD --headless --port auto --bind 127.0.0.1 --window-size 1280x800 --screenshot-to PNG
(`--port auto`: without it, a viewer already listening on the default port 9876 gets the data
instead and no screenshot is written; the software Vulkan driver is mesa-vulkan-drivers/llvmpipe).

stdout: JSON {path, width, height, colors, std, dominant, viewport, seconds?}. Exit 0 ok, 1 failed, 2 usage.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

try:
    import numpy as np
    from PIL import Image
except ImportError as e:  # pragma: no cover - environment problem
    sys.exit(
        f"check_screenshot: cannot import {e.name!r} ({e}). Run scripts/setup-python.sh and use "
        "\"$QUAD_VENV/bin/python\" (default target/py-venv/bin/python)."
    )


def note(msg: str) -> None:
    print(f"check_screenshot: {msg}", file=sys.stderr)


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = text.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, got {text!r}")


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
    sys.exit("check_screenshot: the `rerun` CLI was not found (run scripts/setup-python.sh)")


def take_screenshot(rrd: Path, png: Path, window: str, timeout: float) -> float:
    cmd = [find_rerun_cli(), str(rrd), "--headless", "--port", "auto", "--bind", "127.0.0.1",
           "--window-size", window, "--screenshot-to", str(png)]
    env = dict(os.environ)
    runtime = None
    if not env.get("XDG_RUNTIME_DIR"):  # silences "XDG_RUNTIME_DIR is invalid or not set"
        runtime = tempfile.mkdtemp(prefix="rerun-xdg-")
        env["XDG_RUNTIME_DIR"] = runtime
    if png.exists():
        png.unlink()
    t0 = time.monotonic()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        sys.exit(f"check_screenshot: FAIL: `{' '.join(cmd)}` did not finish in {timeout:.0f} s")
    finally:
        if runtime:
            shutil.rmtree(runtime, ignore_errors=True)
    dt = time.monotonic() - t0
    if p.returncode != 0 or not png.exists():
        tail = "\n".join((p.stdout + p.stderr).strip().splitlines()[-25:])
        sys.exit(f"check_screenshot: FAIL: `{' '.join(cmd)}` exited {p.returncode} "
                 f"{'without writing ' + str(png) if not png.exists() else ''}:\n{tail}")
    note(f"screenshot of {rrd} written to {png} in {dt:.1f} s")
    return dt


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("png", type=Path)
    ap.add_argument("--min-size", type=parse_size, default=(640, 400), metavar="WxH")
    ap.add_argument("--min-colors", type=int, default=64, help="more than this many distinct colors")
    ap.add_argument("--min-std", type=float, default=8.0, help="grey-level standard deviation above this")
    ap.add_argument("--max-dominant", type=float, default=0.97, help="largest share one color may cover")
    ap.add_argument("--viewport-region", default="0.17,0.05,0.74,0.68", metavar="X0,Y0,X1,Y1")
    ap.add_argument("--viewport-min-colors", type=int, default=16)
    ap.add_argument("--no-viewport-check", action="store_true")
    ap.add_argument("--from-rrd", type=Path, help="first take the screenshot of this .rrd, headless")
    ap.add_argument("--window-size", default="1280x800", help="viewer window size for --from-rrd")
    ap.add_argument("--timeout", type=float, default=180.0, help="seconds allowed for --from-rrd")
    args = ap.parse_args(argv)

    seconds = None
    if args.from_rrd:
        if not args.from_rrd.is_file():
            note(f"FAIL: {args.from_rrd} does not exist")
            return 2
        args.png.parent.mkdir(parents=True, exist_ok=True)
        seconds = take_screenshot(args.from_rrd, args.png, args.window_size, args.timeout)

    if not args.png.is_file():
        note(f"FAIL: {args.png} does not exist")
        return 1
    try:
        with Image.open(args.png) as im:
            fmt = im.format
            rgb = np.asarray(im.convert("RGB"))
    except Exception as e:  # noqa: BLE001
        note(f"FAIL: {args.png} is not a readable image: {type(e).__name__}: {e}")
        return 1

    h, w = rgb.shape[:2]
    packed = (rgb[..., 0].astype(np.uint32) << 16) | (rgb[..., 1].astype(np.uint32) << 8) | rgb[..., 2]
    _, counts = np.unique(packed.ravel(), return_counts=True)
    grey = rgb.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
    result = {
        "path": str(args.png),
        "format": fmt,
        "width": int(w),
        "height": int(h),
        "colors": int(counts.size),
        "std": round(float(grey.std()), 3),
        "dominant": round(float(counts.max() / counts.sum()), 4),
    }
    if seconds is not None:
        result["seconds"] = round(seconds, 2)
    try:
        x0, y0, x1, y1 = (float(v) for v in args.viewport_region.split(","))
        assert 0 <= x0 < x1 <= 1 and 0 <= y0 < y1 <= 1
    except (ValueError, AssertionError):
        note(f"bad --viewport-region {args.viewport_region!r} (fractions X0,Y0,X1,Y1)")
        return 2
    region = packed[int(y0 * h):int(y1 * h), int(x0 * w):int(x1 * w)]
    _, rcounts = np.unique(region.ravel(), return_counts=True)
    result["viewport"] = {
        "colors": int(rcounts.size),
        "dominant": round(float(rcounts.max() / rcounts.sum()), 4) if rcounts.size else 1.0,
    }
    print(json.dumps(result))

    failures = []
    if fmt != "PNG":
        failures.append(f"not a PNG (format {fmt})")
    mw, mh = args.min_size
    if w < mw or h < mh:
        failures.append(f"{w}x{h} is smaller than {mw}x{mh}")
    if counts.size <= args.min_colors:
        failures.append(f"only {counts.size} distinct colors (need > {args.min_colors}): blank?")
    if result["std"] <= args.min_std:
        failures.append(f"grey-level std {result['std']} <= {args.min_std}: blank?")
    if result["dominant"] > args.max_dominant:
        failures.append(f"one color covers {result['dominant']:.1%} of the image (max {args.max_dominant:.0%}): blank?")
    if not args.no_viewport_check:
        vp = result["viewport"]
        if vp["colors"] <= args.viewport_min_colors or vp["dominant"] > 0.98:
            failures.append(f"the view area {args.viewport_region} is flat ({vp['colors']} colors, "
                            f"{vp['dominant']:.1%} one color): no view shows data?")
    if failures:
        for f in failures:
            note(f"FAIL: {args.png}: {f}")
        return 1
    note(f"OK: {args.png}: {w}x{h}, {counts.size} colors, std {result['std']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
