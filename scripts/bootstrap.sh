#!/usr/bin/env bash
# Sets up everything ElasticFlow needs on a fresh machine, idempotently:
#   - a git-ignored virtual environment in .venv (created when missing),
#   - the package installed editable into it with its test extras (maturin builds the Rust
#     extension) and the pins of scripts/constraints.txt, re-run only when the build inputs
#     changed (Rust sources, manifests, the pins).
# Needs python3 (>= 3.10) with venv, and a Rust toolchain (cargo) on PATH.
# Usage: source scripts/bootstrap.sh   (or run it; it prints nothing when already up to date)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

PYTHON="${PYTHON:-python3}"
command -v "$PYTHON" >/dev/null || { echo "bootstrap: $PYTHON not found (need Python >= 3.10)" >&2; exit 1; }
command -v cargo >/dev/null || { echo "bootstrap: cargo not found (need a Rust toolchain)" >&2; exit 1; }

if [ ! -x .venv/bin/python ]; then
  echo "bootstrap: creating .venv" >&2
  "$PYTHON" -m venv .venv
fi

# Everything that changes the built package.
inputs_hash() {
  {
    cat pyproject.toml Cargo.toml Cargo.lock scripts/constraints.txt 2>/dev/null
    find crates -type f \( -name '*.rs' -o -name 'Cargo.toml' \) -print0 | sort -z | xargs -0 cat
    .venv/bin/python -c 'import sys; print(sys.version)'
  } | sha256sum | cut -d' ' -f1
}

want="$(inputs_hash)"
have="$(cat .venv/.elasticflow-stamp 2>/dev/null || true)"
if [ "$want" != "$have" ] || ! .venv/bin/python -c 'import elasticflow._core' 2>/dev/null; then
  echo "bootstrap: installing elasticflow (editable, with test extras) into .venv" >&2
  .venv/bin/python -m pip install -q --upgrade pip
  # pinned to scripts/constraints.txt (torch: the version the shipped package was compiled with)
  .venv/bin/python -m pip install -q -e '.[test]' -c scripts/constraints.txt
  echo "$want" > .venv/.elasticflow-stamp
fi
