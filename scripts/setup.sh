#!/usr/bin/env bash
# Set up everything nbv-grasp needs on a fresh Debian machine (root) with Python 3.11:
# Debian libraries open3d links against, a virtual environment in .venv, the project and its
# dev tools. Idempotent: a second run only checks, and takes about a second.
set -euo pipefail
cd "$(dirname "$0")/.."

need=()
for pkg in libusb-1.0-0 libgomp1 libgl1 libegl1; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "ok installed" || need+=("$pkg")
done
if [ ${#need[@]} -gt 0 ]; then
  echo "setup: installing Debian packages: ${need[*]}" >&2
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}" >/dev/null
fi

PY="${PYTHON:-python3.11}"
command -v "$PY" >/dev/null || PY=python3
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $($PY --version)" >&2
  "$PY" -m venv .venv
fi

stamp="$(sha256sum pyproject.toml | cut -c1-16)"
if [ "$(cat .venv/.setup-stamp 2>/dev/null || true)" != "$stamp" ]; then
  echo "setup: installing nbv-grasp and its dependencies into .venv" >&2
  .venv/bin/python -m pip install -q --disable-pip-version-check --upgrade pip >/dev/null
  .venv/bin/python -m pip install -q --disable-pip-version-check -e '.[dev]'
  echo "$stamp" > .venv/.setup-stamp
fi
