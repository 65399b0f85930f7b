#!/usr/bin/env bash
# A wheel built from this repository, installed into a fresh virtualenv outside it, runs a scenario on
# sim:// (the firmware core and the physics compiled from the wheel's own sources) and the paper's
# reproduction. The dependencies come from the project's virtualenv (no download); emass only from the wheel.
set -euo pipefail
repo=$(cd "$(dirname "$0")/../.." && pwd)
venv_py="$repo/.venv/bin/python"
work=$(mktemp -d "${TMPDIR:-/tmp}/emass-wheel.XXXXXX")
trap 'rm -rf "$work"' EXIT
echo "== wheel check: build"
if ! "$repo/.venv/bin/pip" wheel -q --no-deps -w "$work/wheel" "$repo" > "$work/build.log" 2>&1; then
  cat "$work/build.log"; exit 1
fi
"$venv_py" -m venv --without-pip "$work/venv"
site=$("$venv_py" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
vsite=$("$work/venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
echo "$site" > "$vsite/zz_emass_dependencies.pth"
"$repo/.venv/bin/pip" --python "$work/venv/bin/python" install -q --no-deps "$work"/wheel/emass-*.whl
cd "$work"
export EMASS_CACHE_DIR="$work/cache" EMASS_DATA_DIR="$work/data" HOME="$work/home"
mkdir -p "$HOME"
"$work/venv/bin/python" - <<'PY'
import sys
import emass
assert emass.__file__.startswith(sys.prefix), f"emass imported from {emass.__file__}, not the wheel"
PY
echo "== wheel check: emass run 1 --port sim://"
timeout 300 "$work/venv/bin/emass" run 1 --port sim:// --no-rrd --json > run.json
"$work/venv/bin/python" -c 'import json; r = json.load(open("run.json")); assert r["status"] == "success", r; print("   ", r["status"], r["settle_time_s"], "s")'
ls "$work"/cache/emass_fw_sitl_*.so "$work"/cache/emass_kernel_*.so >/dev/null  # built from the wheel's sources
echo "== wheel check: emass sim reproduce"
timeout 600 "$work/venv/bin/emass" sim reproduce --out repro > /dev/null
test -s repro/reproduction.json
echo "wheel check: passed"
