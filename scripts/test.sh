#!/usr/bin/env bash
# The test command: checks the formatting (`cargo fmt --all` mends it), builds every binary in
# release (the end-to-end tests spawn them), then runs the whole workspace's tests. Other arguments go to the test binaries.
#   scripts/test.sh --long   the long variants too (#[ignore]d: the 20-schedule chaos run and
#                            the 10-minute soak), after the suite
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
source "$ROOT/scripts/setup.sh"
LONG=0
ARGS=()
for a in "$@"; do
  if [ "$a" = "--long" ]; then LONG=1; else ARGS+=("$a"); fi
done
# formatting first: a second, not a build
if ! cargo fmt --version >/dev/null 2>&1 && command -v rustup >/dev/null 2>&1; then
  rustup component add rustfmt
fi
cargo fmt --all -- --check
cargo build --release --workspace --bins
cargo test --release --workspace -- ${ARGS[@]+"${ARGS[@]}"}
if [ "$LONG" = 1 ]; then
  cargo test --release -p integration-tests --test chaos --test soak -- --ignored --nocapture
fi
