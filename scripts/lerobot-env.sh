#!/usr/bin/env bash
# Sets up the LeRobot environment, idempotently: a git-ignored virtual environment in
# .venv-lerobot (Python 3.12: lerobot needs >= 3.12) holding lerobot 0.7.1, ElasticFlow
# (editable, with its train/sim/lerobot extras) and the plugin plugins/lerobot_policy_elasticflow
# (editable, with LeRobot's Diffusion Policy), pinned by scripts/constraints.txt and
# scripts/constraints-lerobot.txt. It reinstalls only when a manifest, a pin or a Rust source
# changed, so a second run starts at once. The main .venv never needs it.
# Python 3.12: $PYTHON312, else python3.12 on PATH, else pyenv's newest 3.12.
# Usage: bash scripts/lerobot-env.sh   (prints nothing when already up to date)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
VENV=.venv-lerobot

# A candidate counts only if it runs and is 3.12 (a pyenv shim of an unselected version fails).
is_312() { "$1" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))' 2>/dev/null; }
find_python() {
  if [ -n "${PYTHON312:-}" ]; then echo "$PYTHON312"; return; fi
  local p
  if p="$(command -v python3.12)" && is_312 "$p"; then echo "$p"; return; fi
  for p in $(ls -d "${PYENV_ROOT:-$HOME/.pyenv}"/versions/3.12* 2>/dev/null | sort -V -r); do
    if is_312 "$p/bin/python3.12"; then echo "$p/bin/python3.12"; return; fi
  done
  echo "lerobot-env: no Python 3.12 found (lerobot needs >= 3.12); set PYTHON312=/path/to/python3.12" >&2
  exit 1
}
command -v cargo >/dev/null || { echo "lerobot-env: cargo not found (need a Rust toolchain)" >&2; exit 1; }

if [ ! -x "$VENV/bin/python" ]; then
  PY="$(find_python)"
  echo "lerobot-env: creating $VENV with $PY" >&2
  rm -rf "$VENV"  # a half-made one from an interrupted run
  "$PY" -m venv "$VENV"
fi

inputs_hash() {
  {
    cat pyproject.toml Cargo.toml Cargo.lock scripts/constraints.txt scripts/constraints-lerobot.txt \
        plugins/lerobot_policy_elasticflow/pyproject.toml 2>/dev/null
    find crates -type f \( -name '*.rs' -o -name 'Cargo.toml' \) -print0 | sort -z | xargs -0 cat
    "$VENV/bin/python" -c 'import sys; print(sys.version)'
  } | sha256sum | cut -d' ' -f1
}

want="$(inputs_hash)"
have="$(cat "$VENV/.elasticflow-stamp" 2>/dev/null || true)"
if [ "$want" != "$have" ] || ! "$VENV/bin/python" -c 'import elasticflow._core, lerobot_policy_elasticflow' 2>/dev/null; then
  echo "lerobot-env: installing lerobot, elasticflow and lerobot_policy_elasticflow into $VENV" >&2
  "$VENV/bin/python" -m pip install -q --upgrade pip
  "$VENV/bin/python" -m pip install -q -c scripts/constraints.txt -c scripts/constraints-lerobot.txt \
    -e '.[train,sim,lerobot]' -e 'plugins/lerobot_policy_elasticflow[peers]' 'pytest>=8'
  echo "$want" > "$VENV/.elasticflow-stamp"
fi
