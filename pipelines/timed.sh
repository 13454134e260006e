#!/usr/bin/env bash
# Run a pipeline stage and append "<seconds>\t<command>" to a timings file.
# Usage: timed.sh TIMINGS_FILE COMMAND [ARGS...]
set -u
log="$1"; shift
start=$(date +%s.%N)
"$@"
rc=$?
end=$(date +%s.%N)
if [ $rc -eq 0 ]; then
  mkdir -p "$(dirname "$log")"
  secs=$(awk -v a="$start" -v b="$end" 'BEGIN { printf "%.3f", b - a }')
  printf '%s\t%s\n' "$secs" "$(basename "$1") ${*:2}" >> "$log"
fi
exit $rc
