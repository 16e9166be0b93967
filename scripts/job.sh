#!/usr/bin/env bash
# Quick-start command (a): set everything up (idempotent), then run the default end-to-end job.
# Today the job is the machine check (one rendered ManiSkill frame); it grows into
# collect demos -> train -> evaluate on the StackBlocks twin as those parts land.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/setup.sh"
cd "$ROOT"
exec .venv/bin/e3flow doctor --out outputs/doctor "$@"
