#!/usr/bin/env bash
# Create (or reuse) the project's virtual environment in .venv with Python 3.12 and install
# this repository into it with its test and MetaWorld extras. Idempotent: it reinstalls only
# when pyproject.toml changed. Everything comes from the package registries (PyPI).
set -euo pipefail
cd "$(dirname "$0")/.."

find_python() {
  for candidate in "${PYTHON:-}" python3.12 "$(pyenv prefix 3.12 2>/dev/null)/bin/python3.12" \
                   /root/.pyenv/versions/3.12*/bin/python3.12 /usr/bin/python3.12; do
    [ -n "$candidate" ] && command -v "$candidate" >/dev/null 2>&1 && "$candidate" -c \
      'import sys; sys.exit(sys.version_info[:2] != (3, 12))' 2>/dev/null && { command -v "$candidate"; return; }
  done
  echo "bootstrap: Python 3.12 not found (lerobot 0.6 needs it); install it or set PYTHON=/path/to/python3.12" >&2
  exit 1
}

if [ ! -x .venv/bin/python ]; then
  py=$(find_python)
  echo "bootstrap: creating .venv with $py"
  "$py" -m venv .venv
fi
stamp=.venv/.trajfm-installed
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "bootstrap: installing lerobot_trajfm and its dependencies (first time: a few minutes)"
  .venv/bin/python -m pip install --quiet --upgrade pip
  .venv/bin/python -m pip install --quiet -e ".[test,metaworld]"
  echo "$want" > "$stamp"
fi

# LeRobot decodes dataset videos with torchcodec, which needs FFmpeg's shared libraries. Without
# them every command that opens a video dataset prints a ~100-line traceback and falls back to
# PyAV (measured here: torchcodec ~4.5 ms against PyAV ~8-10 ms of CPU per RGB frame). Install
# the OS's FFmpeg (Debian/Ubuntu, as root) once per venv; elsewhere say what is missing.
ffmpeg_stamp=.venv/.trajfm-ffmpeg
if [ ! -f "$ffmpeg_stamp" ]; then
  if .venv/bin/python -c "import torchcodec" >/dev/null 2>&1; then
    touch "$ffmpeg_stamp"
  elif command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    echo "bootstrap: installing FFmpeg's shared libraries for torchcodec (apt-get)"
    export DEBIAN_FRONTEND=noninteractive
    { apt-get install -y -q --no-install-recommends ffmpeg >/dev/null 2>&1 \
      || { apt-get update -q >/dev/null 2>&1 && apt-get install -y -q --no-install-recommends ffmpeg >/dev/null 2>&1; }; } \
      || echo "bootstrap: apt-get could not install ffmpeg; LeRobot will fall back to PyAV" >&2
    if .venv/bin/python -c "import torchcodec" >/dev/null 2>&1; then touch "$ffmpeg_stamp"; fi
  else
    echo "bootstrap: torchcodec cannot load FFmpeg's shared libraries (install FFmpeg 4-8, e.g." \
         "'apt-get install ffmpeg'); LeRobot falls back to PyAV and prints a long warning" >&2
    touch "$ffmpeg_stamp"
  fi
fi
