#!/usr/bin/env bash
# A time-boxed libFuzzer run that prints only its last lines and exits with the fuzzer's status, so a crash,
# leak or sanitizer report fails the caller. On failure the end of the report is shown, not just 3 lines.
#   tests/tools/run_fuzz.sh BIN SECONDS CORPUS_DIR...   (new inputs go to the first CORPUS_DIR; crash
#   files to the directory of BIN)
set -euo pipefail
if [ $# -lt 3 ]; then
  echo "usage: $0 BIN SECONDS CORPUS_DIR..." >&2
  exit 2
fi
bin=$1 seconds=$2
shift 2
if [ ! -x "$bin" ]; then
  echo "run_fuzz: no fuzz target at $bin" >&2
  exit 2
fi
mkdir -p "$1"
log=$(mktemp)
trap 'rm -f "$log"' EXIT
status=0
"$bin" -max_total_time="$seconds" -max_len=512 -print_final_stats=0 \
  -artifact_prefix="$(dirname "$bin")/" "$@" >"$log" 2>&1 || status=$?
if [ "$status" -eq 0 ]; then
  tail -n 3 "$log"
else
  tail -n 40 "$log"
  echo "run_fuzz: $bin exited with status $status" >&2
fi
exit "$status"
