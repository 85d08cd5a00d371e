#!/usr/bin/env bash
# Set up (if needed), then run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# One worker per core (CI: 2), whole files per worker so a module's fixtures are built once.
exec .venv/bin/python -m pytest -q -n auto --dist loadfile "$@"
