#!/usr/bin/env bash
# One entry point for set-up and the main jobs; see README.md.
#   bash dev.sh demo [args]   set up .venv if needed, then run `cm-mitsuba demo` (writes out/)
#   bash dev.sh test [args]   set up .venv if needed, then run the test suite
set -euo pipefail
cd "$(dirname "$0")"
VENV=${CM_MITSUBA_VENV:-.venv}
PY=${PYTHON:-python3}

ensure_venv() {
  if [ ! -x "$VENV/bin/python" ]; then
    if ! "$PY" -m venv "$VENV" >/dev/null 2>&1; then
      echo "dev.sh: python venv support missing; installing python3-venv with apt" >&2
      apt-get update -qq && apt-get install -y -qq python3-venv >/dev/null
      "$PY" -m venv "$VENV"
    fi
  fi
  # Reinstall only when the dependency list changed.
  local stamp="$VENV/.installed-$(sha1sum pyproject.toml | cut -c1-12)"
  if [ ! -f "$stamp" ]; then
    echo "dev.sh: installing cm_mitsuba and its dependencies into $VENV" >&2
    "$VENV/bin/python" -m pip install -q --disable-pip-version-check -e ".[test]"
    rm -f "$VENV"/.installed-* && touch "$stamp"
  fi
}

cmd=${1:-}
[ $# -gt 0 ] && shift
case "$cmd" in
  demo) ensure_venv; exec "$VENV/bin/cm-mitsuba" demo "$@" ;;
  test) ensure_venv; exec "$VENV/bin/python" -m pytest -q -n 2 --dist loadfile "$@" ;;
  *) echo "usage: bash dev.sh {demo|test} [args]" >&2; exit 2 ;;
esac
