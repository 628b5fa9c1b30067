#!/usr/bin/env bash
# Create ./.venv with gsffkit and its test tools on a fresh Debian/Ubuntu x86_64 machine.
# torch goes in first (the local CPU wheel, 2.13.0) so pip never pulls a multi-GB CUDA build.
# GPU users: install your own CUDA torch into .venv first (it is kept), or set
#   GSFFKIT_TORCH="torch==2.13.0 --index-url https://download.pytorch.org/whl/cu126"
# (gsplat, for the CUDA backend, is in the dev extra installed here; elsewhere the gpu extra).
set -euo pipefail
cd "$(dirname "$0")/.."

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  # open3d's wheels link libusb-1.0 (dependencies.md section 1).
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
  $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null 2>&1 \
    || { $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libusb-1.0-0; }
fi

if ! command -v chromium >/dev/null 2>&1 && ! command -v chromium-browser >/dev/null 2>&1 \
   && command -v apt-get >/dev/null 2>&1; then
  # headless chromium opens the HTML report in tests/eval/test_report_html.py (skipped without it);
  # only as root or with password-less sudo, and a failure leaves the set-up going
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
  if [ -z "$SUDO" ] || sudo -n true 2>/dev/null; then
    { $SUDO apt-get install -y -qq chromium >/dev/null 2>&1 \
      || { $SUDO apt-get update -qq >/dev/null 2>&1 && $SUDO apt-get install -y -qq chromium >/dev/null 2>&1; }; } \
      || echo "setup: could not install chromium; the report's browser test will skip" >&2
  fi
fi

[ -x .venv/bin/python ] || python3 -m venv .venv
if ! .venv/bin/python -c "import torch" >/dev/null 2>&1; then
  # shellcheck disable=SC2086
  .venv/bin/pip install -q ${GSFFKIT_TORCH:-torch==2.13.0}
fi
.venv/bin/pip install -q -e ".[${GSFFKIT_EXTRAS:-dev}]"

# Test-only node tools for the glTF export checks (tests skip without them): the Khronos
# validator and PlayCanvas splat-transform, into .cache/npm (git-ignored). Best effort only.
if command -v npm >/dev/null 2>&1 \
   && { [ ! -d .cache/npm/node_modules/gltf-validator ] || [ ! -d .cache/npm/node_modules/@playcanvas/splat-transform ]; }; then
  npm install --silent --no-fund --no-audit --prefix .cache/npm gltf-validator @playcanvas/splat-transform >/dev/null 2>&1 \
    || echo "setup: npm install of gltf-validator / splat-transform failed; their export tests will skip" >&2
fi
