#!/usr/bin/env bash
# Fresh-machine install: system GL libraries for headless MuJoCo rendering, then a new virtual
# environment (.venv) with CoMani and its pinned stack. Safe to re-run.
#   COMANI_EXTRAS   pip extras to install (default "dev,language")
#   COMANI_VENV     where the virtual environment goes (default .venv)
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${COMANI_EXTRAS:-dev,language}"
venv="${COMANI_VENV:-.venv}"

# EGL (Mesa llvmpipe) for MUJOCO_GL=egl, OSMesa as the fallback renderer.
need=()
for pkg in libegl1 libgl1-mesa-dri libosmesa6; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
if [ ${#need[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq && apt-get install -y -qq "${need[@]}" >/dev/null
  else
    echo "install.sh: missing system packages ${need[*]}; run: sudo apt-get install ${need[*]}" >&2
  fi
fi

# A fresh venv: downgrading mujoco inside an old one leaves mujoco-core behind and breaks it.
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
"$venv/bin/python" -m pip install -q --upgrade pip
# torch first and pinned: 2.13.0 is the CPU wheel here; letting a dependency pick torch can pull
# a multi-GB CUDA build.
"$venv/bin/python" -m pip install -q "torch==2.13.0" "numpy<2"
"$venv/bin/python" -m pip install -q -e ".[${extras}]"
"$venv/bin/comani" --version
