#!/usr/bin/env bash
# Installs what featnet-jax needs on a fresh Debian/Ubuntu machine: the system libraries that
# open3d loads (libusb, OpenGL, OpenMP) and the Python package with its test extras.
set -euo pipefail
cd "$(dirname "$0")"
APT_PKGS="libusb-1.0-0 libgl1 libgomp1"
missing=""
for p in $APT_PKGS; do dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"; done
if [ -n "$missing" ]; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $missing
fi
python3 -m pip install -q --disable-pip-version-check -e ".[test]"
