#!/usr/bin/env bash
# The main job on the built-in synthetic scene: ingest -> SLAM with ground-truth labels -> export.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export GSFFKIT_HOME="${GSFFKIT_HOME:-./gsff-work}"
.venv/bin/gsffkit ingest synthetic/room --overwrite
.venv/bin/gsffkit info
.venv/bin/gsffkit run --priors gt
.venv/bin/gsffkit export --format ply-semantic --overwrite
