#!/usr/bin/env bash
# One entry point for set-up and the main jobs; see README.md.
#   bash dev.sh demo [args]   set up .venv from requirements.lock if needed, then run `cm-mitsuba demo` (writes out/)
#   bash dev.sh test [args]   set up .venv from requirements.lock if needed, then run the test suite
#   bash dev.sh lock [REQ..]  re-resolve the newest compatible releases in a scratch venv and rewrite
#                             requirements.lock, holding back any REQ (e.g. manifold3d==3.5.5) (then run the tests and the demo before committing it)
set -euo pipefail
cd "$(dirname "$0")"
VENV=${CM_MITSUBA_VENV:-.venv}
PY=${PYTHON:-python3}
LOCK=requirements.lock

make_venv() {  # make_venv DIR
  if [ ! -x "$1/bin/python" ]; then
    if ! "$PY" -m venv "$1" >/dev/null 2>&1; then
      echo "dev.sh: python venv support missing; installing python3-venv with apt" >&2
      apt-get update -qq && apt-get install -y -qq python3-venv >/dev/null
      "$PY" -m venv "$1"
    fi
  fi
}

ensure_venv() {
  make_venv "$VENV"
  # Reinstall only when the lock or the package's metadata changed.
  local stamp="$VENV/.installed-$(cat "$LOCK" pyproject.toml | sha1sum | cut -c1-12)"
  if [ ! -f "$stamp" ]; then
    echo "dev.sh: installing the locked dependencies ($LOCK) and cm_mitsuba into $VENV" >&2
    # Exactly the locked versions (every transitive dependency is pinned), then the package
    # itself without resolving anything, then a check that the lock satisfies pyproject.toml.
    "$VENV/bin/python" -m pip install -q --disable-pip-version-check -r "$LOCK"
    "$VENV/bin/python" -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e .
    "$VENV/bin/python" -m pip check >&2
    rm -f "$VENV"/.installed-* && touch "$stamp"
  fi
}

scratch=""
refresh_lock() {
  scratch=$(mktemp -d)
  trap '[ -n "$scratch" ] && rm -rf "$scratch"' EXIT
  make_venv "$scratch/venv"
  "$scratch/venv/bin/python" -m pip install -q --disable-pip-version-check --upgrade pip setuptools wheel
  "$scratch/venv/bin/python" -m pip install -q --disable-pip-version-check ".[test,cluster]" "$@"
  {
    echo "# Every dependency of cm_mitsuba[test,cluster], pinned: what the test suite and the demo were run with."
    echo "# Made by 'bash dev.sh lock' on $(date -u +%Y-%m-%d) for CPython $("$scratch/venv/bin/python" -c 'import sys; print(sys.version.split()[0])') on $(uname -s) $(uname -m)."
    echo "# Do not edit by hand; a new version of anything is a change to test (see README, 'Dependencies')."
    "$scratch/venv/bin/python" -m pip freeze --all --exclude cm_mitsuba --exclude pip | sort -f
  } > "$LOCK.new"
  mv "$LOCK.new" "$LOCK"
  echo "dev.sh: wrote $LOCK; now run 'bash dev.sh test' and 'bash dev.sh demo' and compare with the last lock" >&2
}

cmd=${1:-}
[ $# -gt 0 ] && shift
case "$cmd" in
  demo) ensure_venv; exec "$VENV/bin/cm-mitsuba" demo "$@" ;;
  test) ensure_venv; exec "$VENV/bin/python" -m pytest -q -n 2 --dist loadfile "$@" ;;
  lock) refresh_lock "$@" ;;
  *) echo "usage: bash dev.sh {demo|test|lock} [args]" >&2; exit 2 ;;
esac
