#!/usr/bin/env bash
# Every test: sets everything up (idempotent), then lints and runs `cargo test` and `pytest`.
# Extra arguments go to pytest.
# Quick pytest part (<1 min after lint + cargo test): bash scripts/test.sh -m "not slow and not mujoco and not realtime"
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash scripts/bootstrap.sh
export PATH="$ROOT/.venv/bin:$PATH"

echo "== lint: cargo fmt, cargo clippy, ruff, mypy"
cargo fmt --all -- --check
cargo clippy --workspace --all-targets --quiet -- -D warnings
ruff check python tests benches experiments
ruff format --check python tests benches experiments
mypy python/elasticflow

echo "== cargo test"
cargo test --quiet

echo "== pytest"
python -m pytest -q "$@"
