#!/usr/bin/env bash
# Set up (if needed), then run the whole tool on built-in simulated data. Outputs go to out/demo.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/fruittrack demo out/demo "$@"
