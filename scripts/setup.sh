#!/usr/bin/env bash
# Installs everything fruittrack needs on a fresh Debian/Ubuntu machine (as root, Python >= 3.10):
# the system library open3d links against, then a virtual environment in .venv with the package and test tools.
# Idempotent: a second run only checks.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}

need_apt=()
# open3d needs libusb-1.0 and OpenMP at run time; venv needs python3-venv on Debian.
ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || need_apt+=(libusb-1.0-0)
ldconfig -p 2>/dev/null | grep -q 'libgomp.so.1' || need_apt+=(libgomp1)
"$PY" -c 'import venv, ensurepip' 2>/dev/null || need_apt+=(python3-venv)
# The season report test opens report.html in a real headless browser: Debian's chromium, driven by playwright
# (pip, test extra) with its executable path; 'playwright install' downloads a browser and does not work here.
command -v chromium >/dev/null || command -v chromium-browser >/dev/null || need_apt+=(chromium)
if [ ${#need_apt[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup: installing system packages: ${need_apt[*]}" >&2
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need_apt[@]}" >/dev/null
  else
    echo "setup: please install the system packages: ${need_apt[*]}" >&2
    exit 1
  fi
fi

stamp=.venv/.fruittrack-installed
want="$(sha256sum pyproject.toml scripts/setup.sh | sha256sum | cut -c1-16)"
if [ ! -x .venv/bin/python ] || [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "setup: creating .venv and installing fruittrack (first run takes a few minutes)" >&2
  [ -x .venv/bin/python ] || "$PY" -m venv .venv
  .venv/bin/python -m pip install -q --disable-pip-version-check --upgrade pip 2>&1 | grep -v '^WARNING: Location' || true
  .venv/bin/python -m pip install -q --disable-pip-version-check -e '.[test]' 2>&1 | grep -v '^WARNING: Location' || true
  # TrackEval (HOTA reference, tests only): its wheel pins the GUI opencv, so install it without dependencies.
  .venv/bin/python -m pip install -q --disable-pip-version-check --no-deps 'trackeval==1.3.0' 2>&1 | grep -v '^WARNING: Location' || true
  .venv/bin/python -c 'import fruittrack, open3d, onnxruntime, cv2' || { echo "setup: install failed" >&2; exit 1; }
  echo "$want" > "$stamp"
fi
