#!/usr/bin/env bash
# Install srwm into .venv (Python 3.12) with its test and Ray extras (datatrove's Ray executor), and its LeRobot policy plugin
# (lerobot_policy_srwm/). Safe to re-run: an install whose inputs (the two pyproject.toml files)
# have not changed is reused.
set -euo pipefail
cd "$(dirname "$0")/.."

find_python312() {
  if command -v python3.12 >/dev/null 2>&1 && python3.12 -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null; then
    command -v python3.12; return
  fi
  local root
  root=$(pyenv root 2>/dev/null || echo "$HOME/.pyenv")
  for p in "$root"/versions/3.12.*/bin/python3.12 /usr/bin/python3.12 /usr/local/bin/python3.12; do
    [ -x "$p" ] && { echo "$p"; return; }
  done
  echo "install.sh: Python 3.12 not found (needed by lerobot 0.6); install it, e.g. 'pyenv install 3.12'" >&2
  exit 1
}

# FFmpeg shared libraries let torchcodec decode LeRobot videos (else LeRobot falls back to PyAV).
if ! ldconfig -p 2>/dev/null | grep -q libavcodec; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "install.sh: installing Debian ffmpeg (shared libraries for torchcodec)"
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq ffmpeg >/dev/null) \
      || echo "install.sh: ffmpeg install failed; video decoding will use PyAV" >&2
  else
    echo "install.sh: no FFmpeg libraries and no root apt-get; video decoding will use PyAV" >&2
  fi
fi

stamp=.venv/.srwm-install-stamp
want=$(cat pyproject.toml lerobot_policy_srwm/pyproject.toml | sha256sum | cut -c1-16)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && .venv/bin/python -c 'import srwm, lerobot, libero, torch, lerobot_policy_srwm, datatrove, ray' 2>/dev/null; then
  echo "install.sh: .venv is complete (pyproject unchanged)"
  exit 0
fi
if [ ! -x .venv/bin/python ]; then
  py=$(find_python312)
  echo "install.sh: creating .venv with $py"
  "$py" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
echo "install.sh: installing srwm and its dependencies into .venv (a few minutes on a fresh machine)"
.venv/bin/python -m pip install -q -e '.[test,ray]'
# the LeRobot policy plugin (lerobot-eval / lerobot-train find it by its name, lerobot_policy_*)
.venv/bin/python -m pip install -q -e ./lerobot_policy_srwm
echo "$want" > "$stamp"
echo "install.sh: done"
