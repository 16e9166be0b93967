#!/usr/bin/env bash
# Quick-start command (a): set everything up (idempotent), then run the default end-to-end job on the
# StackBlocks twin: collect 50 scripted demos (with execution noise) -> train the cpu preset for 34 minutes ->
# evaluate 20 episodes -> runs/default_job/report.md (success rate with its 95% interval, stages reached, IK
# failures, loss curve, one rollout video); 52-57 minutes on a 2-core machine, depending on its speed. Every stage
# resumes if interrupted.
# Extra arguments go to `e3flow job` (see `.venv/bin/e3flow job --help`).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/setup.sh"
cd "$ROOT"
.venv/bin/e3flow doctor --out outputs/doctor
exec .venv/bin/e3flow job --out runs/default_job "$@"
