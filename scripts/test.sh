#!/usr/bin/env bash
# Quick-start command (b): set everything up (idempotent), then run the whole test suite.
# Extra arguments go to pytest. pytest exits 5 when it collects no test, so an empty suite fails.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/setup.sh"
cd "$ROOT"
exec .venv/bin/python -m pytest "$@"
