#!/usr/bin/env bash
# Installs the Python side of the recording checks (idempotent; execute it or source it).
#
#   scripts/setup-python.sh               # create/refresh the venv, install the apt packages
#   scripts/setup-python.sh --print-venv  # same, then print the venv path as the last stdout line
#   source scripts/setup-python.sh        # same, and export QUAD_VENV / QUAD_PY, put the venv's
#                                         # bin/ (python, rerun) first on PATH
#
# The venv lives at "${QUAD_VENV:-<repo>/target/py-venv}". A stamp file inside it records the
# pinned requirements; when it matches (and the imports work) nothing is installed again.
# Debian packages (the Vulkan driver the headless viewer screenshot needs) are installed with
# apt-get only when `dpkg -s` says they are missing; QUAD_SKIP_APT=1 skips that step.
# Progress and errors go to stderr; stdout carries only the --print-venv line.

# The pins: rerun-sdk must match the Rust `rerun` crate of services/recorder (=0.36.3) and
# iceoryx2 the `iceoryx2` crate (=0.10.0, the Python client of our topics); pymavlink is the
# ground station of the MAVLink tests and mavsdk (4.x wraps MAVSDK's C++ library) the ground-station
# library users fly with; rotorpy and drone-models are other simulators' Crazyflie dynamics, the
# plant's peers; ray runs the sweeps on a cluster (python/quadstack/ray_sweep.py); the others
# are the versions this was validated with.
QUAD_PY_REQUIREMENTS=(
  "rerun-sdk==0.36.3"
  "mcap==1.6.0"
  "mcap-ros2-support==0.6.0"
  "numpy==2.4.6"
  "pyarrow==26.0.1"
  "pillow==13.0.0"
  "iceoryx2==0.10.0"
  "pymavlink==2.4.50"
  "mavsdk==4.1.0"
  "rotorpy==3.0.0"
  "drone-models==0.1.0"
  "ray==2.61.0"
)
QUAD_APT_PACKAGES=(mesa-vulkan-drivers libvulkan1)

_quad_py_log() { echo "setup-python: $*" >&2; }
_quad_py_die() { echo "setup-python: ERROR: $*" >&2; return 1; }

_quad_py_apt() {
  [ "${QUAD_SKIP_APT:-0}" = "1" ] && return 0
  command -v dpkg >/dev/null 2>&1 || { _quad_py_log "no dpkg: skipping ${QUAD_APT_PACKAGES[*]}"; return 0; }
  local missing=() p
  for p in "${QUAD_APT_PACKAGES[@]}"; do
    dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
  done
  [ "${#missing[@]}" -eq 0 ] && return 0
  local sudo=()
  if [ "$(id -u)" -ne 0 ]; then
    command -v sudo >/dev/null 2>&1 || _quad_py_die "need root (or sudo) to apt-get install ${missing[*]}" || return 1
    sudo=(sudo -n)
  fi
  _quad_py_log "apt-get install ${missing[*]}"
  local log
  log="$(mktemp)"
  if ! "${sudo[@]}" env DEBIAN_FRONTEND=noninteractive apt-get update -qq >"$log" 2>&1; then
    cat "$log" >&2; rm -f "$log"
    _quad_py_die "apt-get update failed"; return 1
  fi
  if ! "${sudo[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
      "${missing[@]}" >"$log" 2>&1; then
    cat "$log" >&2; rm -f "$log"
    _quad_py_die "apt-get install ${missing[*]} failed"; return 1
  fi
  rm -f "$log"
}

_quad_py_venv() {
  local venv="$1" base_py="${QUAD_BASE_PYTHON:-python3}"
  local stamp="$venv/.quad-requirements" want
  command -v "$base_py" >/dev/null 2>&1 || _quad_py_die "$base_py not found (set QUAD_BASE_PYTHON)" || return 1
  "$base_py" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 10) else 1)' \
    || _quad_py_die "$base_py is $("$base_py" --version 2>&1); rerun-sdk needs Python >= 3.10" || return 1
  want="$("$base_py" -c 'import sys; print("python %d.%d" % sys.version_info[:2])')"
  want="$want"$'\n'"$(printf '%s\n' "${QUAD_PY_REQUIREMENTS[@]}")"

  if [ -x "$venv/bin/python" ] && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] \
     && [ -x "$venv/bin/rerun" ] \
     && "$venv/bin/python" -c 'import rerun, mcap, mcap_ros2.decoder, numpy, pyarrow, PIL, iceoryx2, pymavlink, mavsdk, rotorpy, drone_models, ray' >/dev/null 2>&1; then
    return 0
  fi

  if [ ! -x "$venv/bin/python" ] || ! "$venv/bin/python" -c 'import sys' >/dev/null 2>&1; then
    _quad_py_log "creating venv $venv"
    rm -rf "$venv"
    mkdir -p "$(dirname "$venv")" || _quad_py_die "cannot create $(dirname "$venv")" || return 1
    "$base_py" -m venv "$venv" || _quad_py_die "python3 -m venv $venv failed" || return 1
  fi
  rm -f "$stamp"
  _quad_py_log "pip install ${QUAD_PY_REQUIREMENTS[*]}"
  PIP_DISABLE_PIP_VERSION_CHECK=1 "$venv/bin/python" -m pip install -q --no-input \
    "${QUAD_PY_REQUIREMENTS[@]}" >&2 \
    || _quad_py_die "pip install into $venv failed" || return 1
  "$venv/bin/python" -c 'import rerun, mcap, mcap_ros2.decoder, numpy, pyarrow, PIL, iceoryx2, pymavlink, mavsdk, rotorpy, drone_models, ray; from rerun.experimental import RrdReader' \
    || _quad_py_die "packages installed but do not import in $venv" || return 1
  [ -x "$venv/bin/rerun" ] || _quad_py_die "rerun CLI missing from $venv/bin" || return 1
  # The viewer/CLI would otherwise try to send anonymous usage events (only PyPI and Debian are
  # reachable here); this is Rerun's documented opt-out (writes ~/.config/rerun/analytics.json).
  "$venv/bin/rerun" analytics disable >/dev/null 2>&1 || true
  printf '%s\n' "$want" > "$stamp"
}

_quad_py_setup() {
  local root venv
  root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)" || return 1
  venv="${QUAD_VENV:-$root/target/py-venv}"
  case "$venv" in /*) ;; *) venv="$PWD/$venv" ;; esac
  _quad_py_apt || return 1
  mkdir -p "$(dirname "$venv")" || _quad_py_die "cannot create $(dirname "$venv")" || return 1
  if command -v flock >/dev/null 2>&1; then
    # Serialise concurrent setups (parallel tests) on one venv.
    ( flock 9; _quad_py_venv "$venv" ) 9>"$venv.lock" || return 1
  else
    _quad_py_venv "$venv" || return 1
  fi
  QUAD_VENV_RESOLVED="$venv"
}

if [ "${BASH_SOURCE[0]}" != "$0" ]; then
  # Sourced: never exit the caller's shell, never change its shell options.
  if _quad_py_setup; then
    export QUAD_VENV="$QUAD_VENV_RESOLVED"
    export QUAD_PY="$QUAD_VENV/bin/python"
    case ":$PATH:" in *":$QUAD_VENV/bin:"*) ;; *) export PATH="$QUAD_VENV/bin:$PATH" ;; esac
    unset QUAD_VENV_RESOLVED
  else
    _quad_py_log "setup failed (see above)"
    return 1
  fi
else
  set -uo pipefail
  print_venv=0
  for arg in "$@"; do
    case "$arg" in
      --print-venv) print_venv=1 ;;
      -h|--help) sed -n '2,13p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
      *) echo "setup-python: unknown argument: $arg" >&2; exit 2 ;;
    esac
  done
  _quad_py_setup || { _quad_py_log "setup failed (see above)"; exit 1; }
  [ "$print_venv" = 1 ] && echo "$QUAD_VENV_RESOLVED"
  exit 0
fi
