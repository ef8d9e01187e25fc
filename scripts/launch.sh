#!/usr/bin/env bash
# The one script: builds the stack in release, then flies the default mission in lockstep
# (calibrate, take off, hover 30 s, land) as separate processes, and writes a run folder under
# recordings/. All arguments go to `flightctl run`; see `scripts/launch.sh --help`.
#   scripts/launch.sh --duration 60 --seed 3 --vehicle mismatch --out /tmp/runs --pipeline quad
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
# shellcheck source=scripts/setup.sh
source "$ROOT/scripts/setup.sh"
if [ "${QUAD_SKIP_BUILD:-0}" != "1" ]; then
  cargo build --release --bins -q
fi
TARGET="${CARGO_TARGET_DIR:-$ROOT/target}"
export QUAD_CONFIG="${QUAD_CONFIG:-$ROOT/config}"
exec "$TARGET/release/flightctl" run "$@"
