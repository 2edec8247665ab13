#!/usr/bin/env bash
# One entry point for set-up and the two everyday jobs:
#   ./dev.sh main   bootstrap if needed, then run the main job on the embedded default (CPU)
#   ./dev.sh test   bootstrap if needed, then run the test suite
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3}
VENV=.venv

bootstrap() {
  if [ ! -x "$VENV/bin/python" ]; then
    "$PY" -m venv "$VENV"
  fi
  # -c pins the CPU torch wheel here; users installing with plain pip keep their own torch.
  "$VENV/bin/pip" install -q --disable-pip-version-check -c constraints-ci.txt -e ".[dev]"
}

cmd=${1:-help}
shift || true
case "$cmd" in
  main) bootstrap; exec "$VENV/bin/python" examples/pretrain.py "$@" ;;
  test) bootstrap; "$VENV/bin/ruff" check . ; exec "$VENV/bin/python" -m pytest tests "$@" ;;
  bootstrap) bootstrap ;;
  *) echo "usage: ./dev.sh {main|test|bootstrap} [args...]"; exit 2 ;;
esac
