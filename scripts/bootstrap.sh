#!/usr/bin/env bash
# Creates ./.venv and installs latentpilot with the extras the demo and the tests need.
# The constraints file pins torch to the CPU build that these machines carry on local disk; a user elsewhere
# installs with plain `pip install -e ".[sim,gcs,train,record]"` and gets whatever torch suits their machine.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -c constraints-ci.txt -e ".[sim,gcs,train,record,dev]"
