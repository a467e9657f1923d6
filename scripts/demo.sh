#!/usr/bin/env bash
# The main job: sets everything up (idempotent), then runs the shipped exported policy
# (models/elasticflow-mt50.pt2) on a MuJoCo Meta-World task in real time at 80 Hz with
# the RealtimeRunner, prints its report and writes out/run.mcap (open it in Foxglove) and
# out/run.json, replacing those of an earlier run (--overwrite). Extra arguments are passed on
# to `elasticflow run` (e.g. --task door-open-v3).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/bootstrap.sh"
mkdir -p "$ROOT/out"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
exec "$ROOT/.venv/bin/elasticflow" run --model default --task drawer-open-v3 --seconds 5 \
  --log "$ROOT/out/run.mcap" --json "$ROOT/out/run.json" --overwrite "$@"
