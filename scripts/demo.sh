#!/usr/bin/env bash
# The main job (README): set up this machine, then generate -> train -> evaluate on the built-in defaults.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
python3 -m pipelines.demo --out "${1:-runs/demo}"
