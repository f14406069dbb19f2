#!/usr/bin/env bash
# One-time set-up on a fresh Debian/Ubuntu machine with Python >= 3.10 (run as root or with sudo).
# Installs the system library open3d needs, a C compiler (if none), a CPU build of torch, and aerolidar
# with every extra.
set -euo pipefail
cd "$(dirname "$0")"
SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libusb-1.0-0
fi
if ! command -v cc >/dev/null 2>&1; then      # the processing unit's C kernels are compiled at install
  $SUDO apt-get update -qq && $SUDO apt-get install -y -qq gcc libc6-dev
fi
python3 -m pip install -q torch==2.13.0     # pinned: an unpinned torch downloads a multi-GB CUDA build
python3 -m pip install -q -e ".[all]"
