#!/usr/bin/env bash
# Every test: sets everything up (idempotent), then lints and runs `cargo test`, `pytest` (the
# main suite, in .venv) and the LeRobot plugin's tests (in .venv-lerobot, which
# scripts/lerobot-env.sh creates). Extra arguments go to the main suite's pytest.
# Quick pytest part (<1 min after lint + cargo test): bash scripts/test.sh -m "not slow and not mujoco and not realtime"
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash scripts/bootstrap.sh
export PATH="$ROOT/.venv/bin:$PATH"

echo "== lint: cargo fmt, cargo clippy, ruff, mypy"
cargo fmt --all -- --check
cargo clippy --workspace --all-targets --quiet -- -D warnings
ruff check python tests benches experiments plugins
ruff format --check python tests benches experiments plugins
mypy python/elasticflow

echo "== cargo test"
cargo test --quiet

echo "== pytest"
python -m pytest -q "$@"

echo "== LeRobot plugin (plugins/lerobot_policy_elasticflow, in .venv-lerobot)"
bash scripts/lerobot-env.sh
HF_HUB_OFFLINE=1 .venv-lerobot/bin/python -m pytest -q -p no:cacheprovider \
  plugins/lerobot_policy_elasticflow/tests
