#!/usr/bin/env bash
# Idempotent set-up: a virtual environment in .venv with matview installed (editable).
#   scripts/setup.sh          runtime only
#   scripts/setup.sh --dev    plus the test tools, Mesa EGL and Debian's chromium (apt-get)
# A second run with unchanged pyproject.toml / constraints installs nothing.
set -euo pipefail
cd "$(dirname "$0")/.."
dev=0; [ "${1:-}" = "--dev" ] && dev=1
py=${PYTHON:-python3}

need_apt=()
have_lib() { ldconfig -p 2>/dev/null | grep -q "$1"; }
have_lib libEGL.so.1 || need_apt+=(libegl1)
[ -e /usr/lib/x86_64-linux-gnu/dri/swrast_dri.so ] || [ -e /usr/lib/aarch64-linux-gnu/dri/swrast_dri.so ] \
  || ls /usr/lib/*/libEGL_mesa.so.0 >/dev/null 2>&1 || need_apt+=(libegl-mesa0 libgl1-mesa-dri)
have_lib libGL.so.1 || need_apt+=(libgl1)
have_lib libXrender.so.1 || need_apt+=(libxrender1)
if [ "$dev" = 1 ]; then command -v chromium >/dev/null || need_apt+=(chromium); fi
if [ ${#need_apt[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup: apt-get install ${need_apt[*]}"
    apt-get update -qq >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need_apt[@]}" >/dev/null
  else
    echo "setup: please install these Debian packages: ${need_apt[*]}" >&2
  fi
fi

[ -x .venv/bin/python ] || "$py" -m venv .venv
extras=""; [ "$dev" = 1 ] && extras="[dev]"
stamp=".venv/.setup-stamp$extras"
want=$(cat pyproject.toml constraints-cpu.txt | sha256sum | cut -d' ' -f1)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  # A machine without an NVIDIA GPU takes the CPU torch pinned in constraints-cpu.txt.
  cons=(); command -v nvidia-smi >/dev/null || cons=(-c constraints-cpu.txt)
  echo "setup: installing matview$extras into .venv (log: .venv/pip.log)"
  if ! .venv/bin/python -m pip install "${cons[@]}" -e ".$extras" > .venv/pip.log 2>&1; then
    grep -v "^WARNING: Location" .venv/pip.log | tail -n 30 >&2
    echo "setup: pip install failed (full log: .venv/pip.log)" >&2
    exit 1
  fi
  echo "$want" > "$stamp"
fi
