#!/usr/bin/env bash
# Set up (if needed), then run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# One worker per core (CI: 2). Work units are files (so a module's fixtures are built once) or the groups
# tests/conftest.py names, longest first in its order (not xdist's by number of tests).
exec .venv/bin/python -m pytest -q -n auto --dist loadgroup --no-loadscope-reorder "$@"
