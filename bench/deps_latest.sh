#!/usr/bin/env bash
# Drift check: install the newest releases of every dependency (ignoring requirements.lock) into a
# scratch venv and run the core geometry tests there, so a breaking release shows up here before
# a user's fresh install meets it. Not part of .ci/run: it depends on what PyPI serves today.
#
#   bash bench/deps_latest.sh [pytest args]
#
# Prints the versions that differ from the lock and the test summary; the last line is a JSON object.
set -uo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
scratch=$(mktemp -d)
trap 'rm -rf "$scratch"' EXIT

"$PY" -m venv "$scratch/venv"
pip="$scratch/venv/bin/python -m pip --disable-pip-version-check -q"
$pip install --upgrade pip setuptools wheel >&2
if ! $pip install ".[test]" >&2; then
  echo '{"installed": false, "tests_passed": false}'
  exit 1
fi

# what moved since the lock
"$scratch/venv/bin/python" - requirements.lock > "$scratch/drift.json" <<'EOF'
import json, sys
from importlib import metadata

locked = {}
for line in open(sys.argv[1]):
    line = line.split("#")[0].strip()
    if "==" in line:
        name, version = line.split("==", 1)
        locked[name.lower().replace("_", "-")] = version.strip()
now = {d.metadata["Name"].lower().replace("_", "-"): d.version for d in metadata.distributions()}
drift = {name: {"lock": locked.get(name), "latest": version} for name, version in sorted(now.items())
         if name in locked and locked[name] != version}
json.dump(drift, sys.stdout)
EOF
echo "versions that differ from requirements.lock:" >&2
"$scratch/venv/bin/python" -c "import json,sys; [print(f'  {k}: {v[\"lock\"]} -> {v[\"latest\"]}', file=sys.stderr) for k,v in json.load(open(sys.argv[1])).items()]" "$scratch/drift.json"

# the core geometry tests: Boolean, preservation, blending, texture regions, export
"$scratch/venv/bin/python" -m pytest -q -p no:cacheprovider -m "not slow" \
  tests/geometry/test_boolean.py tests/geometry/test_preservation.py tests/geometry/test_geometry_blend.py \
  tests/texture/test_texture_regions.py tests/texture/test_export.py "$@" > "$scratch/pytest.log" 2>&1
status=$?
tail -n 15 "$scratch/pytest.log" >&2
summary=$(tail -n 1 "$scratch/pytest.log")
"$scratch/venv/bin/python" -c "import json,sys; print(json.dumps({'installed': True, 'tests_passed': sys.argv[1] == '0', 'summary': sys.argv[2], 'drift': json.load(open(sys.argv[3]))}))" \
  "$status" "$summary" "$scratch/drift.json"
exit $status
