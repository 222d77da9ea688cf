#!/usr/bin/env bash
# The README's first command: installs what it needs, then flies the SITL demo.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
exec .venv/bin/latentpilot-demo "$@"
