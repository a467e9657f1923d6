#!/usr/bin/env bash
# The main job: sets everything up (idempotent), then runs the real-time loop demo.
# Until the RealtimeRunner and the shipped policy exist, this is the Rust hot-path loop demo
# with a synthetic policy (see python/elasticflow/loop_demo.py). Extra arguments are passed on.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/bootstrap.sh"
mkdir -p "$ROOT/out"
exec "$ROOT/.venv/bin/elasticflow" loop-demo --seconds 5 --log "$ROOT/out/loop_demo.mcap" \
  --json "$ROOT/out/loop_demo.json" "$@"
