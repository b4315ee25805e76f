#!/usr/bin/env bash
# Set up .venv with the test extras and SUMO (for the SUMO-in-the-loop test), then lint, check formatting and
# run the tests. `.ci/run` runs exactly this.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh test,sumo
# the report's browser test drives Debian's Chromium; install it where it is missing and we may
if ! command -v chromium >/dev/null 2>&1 || ! command -v chromedriver >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "installing Debian chromium and chromium-driver for the browser tests"
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver) >/dev/null
  else
    echo "note: chromium/chromedriver missing and not installable here: the browser tests will be skipped"
  fi
fi
.venv/bin/ruff check .
.venv/bin/ruff format --check .
OMP_NUM_THREADS=1 .venv/bin/python -m pytest -q "$@"
