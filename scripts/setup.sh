#!/usr/bin/env bash
# Installs what the project needs on a fresh machine (idempotent; sourced by the other scripts).
# Rust comes with the machine; nothing else is needed to build and fly.
if ! command -v cargo >/dev/null 2>&1; then
  if [ -x "$HOME/.cargo/bin/cargo" ]; then
    export PATH="$HOME/.cargo/bin:$PATH"
  else
    echo "cargo not found: install the Rust toolchain (rustup) first" >&2
    exit 1
  fi
fi
