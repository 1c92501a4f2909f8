#!/usr/bin/env bash
# Create .venv with Python >= 3.12, install lerobot-korr (LeRobot 0.6.1, torch, MuJoCo) with its test
# tools and FFmpeg's shared libraries, then run the main job (`lerobot-korr-quickstart`): refine the
# committed diffusion base (policies/dp_one_leg_low) with KORR on one_leg/low for a short budget and
# compare both on the same seeds. KORR_SKIP_DEMO=1 installs only (CI). PYTHON=/path/to/python3.12 picks
# the interpreter.
set -euo pipefail
cd "$(dirname "$0")/.."

is_312() { "$1" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' >/dev/null 2>&1; }

find_python() {
  local cand
  for cand in "${PYTHON:-}" python3.12 python3.13 python3; do
    if [ -n "$cand" ] && is_312 "$cand"; then echo "$cand"; return 0; fi
  done
  # pyenv keeps other versions installed but not on PATH.
  if command -v pyenv >/dev/null 2>&1; then
    for cand in $(pyenv versions --bare 2>/dev/null | grep -E '^3\.1[2-9](\.[0-9]+)?$' | sort -V); do
      cand="$(pyenv root)/versions/$cand/bin/python3"
      if is_312 "$cand"; then echo "$cand"; return 0; fi
    done
  fi
  return 1
}

if [ ! -x .venv/bin/python ] || ! is_312 .venv/bin/python; then
  PY=$(find_python) || { echo "error: lerobot-korr needs Python >= 3.12 (LeRobot 0.6.1); none found" >&2; exit 1; }
  echo "Creating .venv with $PY ($("$PY" --version))"
  rm -rf .venv
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
echo "Installing lerobot-korr and its dependencies (torch is ~3 GB on a fresh machine)..."
.venv/bin/python -m pip install --quiet -e '.[test]'

# LeRobot decodes dataset videos with torchcodec, which loads FFmpeg's shared libraries (4 to 8) on
# import; without them every LeRobot command prints a long traceback before falling back to PyAV.
torchcodec_loads() { .venv/bin/python -c 'import torchcodec' >/dev/null 2>&1; }
if ! torchcodec_loads; then
  if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "Installing FFmpeg's shared libraries for torchcodec (apt-get install ffmpeg)..."
    apt_log=$(mktemp)
    if ! { apt-get update -qq && DEBIAN_FRONTEND=noninteractive \
      apt-get install -y -qq --no-install-recommends ffmpeg; } >"$apt_log" 2>&1; then
      cat "$apt_log" >&2
    fi
    rm -f "$apt_log"
  fi
  if ! torchcodec_loads; then
    echo "note: torchcodec finds no FFmpeg 4-8 shared libraries, so LeRobot commands print a traceback" \
      "and decode videos with PyAV; install FFmpeg (e.g. 'sudo apt-get install ffmpeg') to fix it" >&2
  fi
fi

if [ "${KORR_SKIP_DEMO:-0}" != "1" ]; then
  export MUJOCO_GL="${MUJOCO_GL:-egl}"
  .venv/bin/lerobot-korr-quickstart
fi
