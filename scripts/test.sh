#!/usr/bin/env bash
# The test command: builds every binary in release (the end-to-end tests spawn them), then runs
# the whole workspace's tests. Long variants are marked #[ignore]: scripts/test.sh --include-ignored
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
source "$ROOT/scripts/setup.sh"
cargo build --release --workspace --bins
cargo test --release --workspace -- "$@"
