#!/usr/bin/env bash
# Regenerates reports/ (REPORT.md, every section and figure) from the current code: builds in
# release, then runs every experiment on `course`, `writeup` and `indoor`, the robustness grid
# and the fleet (`flightctl experiment all`). REPORT.md records the hash of the
# code and config it was measured with; the test suite fails when the tree's differs.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
# shellcheck source=scripts/setup.sh
source "$ROOT/scripts/setup.sh"
cargo build --release --bins -q
TARGET="${CARGO_TARGET_DIR:-$ROOT/target}"
rm -rf "$ROOT/reports"
exec "$TARGET/release/flightctl" experiment all --out "$ROOT/reports" "$@"
