#!/usr/bin/env bash
# Write a run's summary.md: the hierarchy table, frequencies, stage timings,
# comparison table and links to the frames. Usage: summary.sh NAME OUTDIR VX_INFO
set -euo pipefail
name="$1"; out="$2"; info="$3"
echo "# voxsim $name run"
echo
echo "Made $(date -u +%Y-%m-%dT%H:%M:%SZ) by \`make $name\`. Every file's own history: \`vx-info FILE\`."
echo
# A section: heading $1, then the output of the command that follows, fenced.
section() {
  echo "## $1"
  echo
  echo '```'
  shift
  "$@"
  echo '```'
  echo
}
# vx-info's summary of a file, without its header line.
info_summary() { "$info" "$1" | sed -n '/^summary:/,$p' | tail -n +2; }
if [ -f "$out/hierarchy.h5" ]; then
  section "Hierarchy (the paper's Table 1)" info_summary "$out/hierarchy.h5"
fi
for m in "$out"/modes_*.h5; do
  [ -f "$m" ] || continue
  section "Modes: $(basename "$m")" info_summary "$m"
done
if [ -f "$out/springs.h5" ]; then
  section "Lattice" info_summary "$out/springs.h5"
fi
# How each direct run chose its step, and the scheme's estimated
# time-discretization error there (docs/dynamics.md, "Time step").
steps=""
for t in "$out"/global_s*.h5 "$out"/direct_s*.h5; do
  [ -f "$t" ] || continue
  line=$("$info" "$t" | sed -n 's#^  /:\(dt\|scheme\|time_step_rule\|time_step_modes\|time_step_error_estimate\) = #\1=#p' | tr '\n' ' ')
  steps="$steps$(basename "$t"): $line"$'\n'
done
if [ -n "$steps" ]; then
  section "Time steps of the direct runs" printf '%s' "$steps"
fi
for c in "$out"/compare_*.txt; do
  [ -f "$c" ] || continue
  section "Refined coarse vs simulated fine: $(basename "$c")" cat "$c"
done
if [ -f "$out/timings.tsv" ]; then
  # timings.tsv grows with every run; the latest run of each stage (a
  # stage: its -o output) made the outputs this summary describes.
  echo "## Stage timings (wall seconds, the latest run of each stage)"
  echo
  echo "| seconds | command |"
  echo "|---:|---|"
  tac "$out/timings.tsv" |
    awk -F'\t' '{ key = $2; n = split($2, w, " ");
                  for (i = 1; i < n; i++) if (w[i] == "-o") key = w[i + 1];
                  if (!seen[key]++) print }' | tac |
    awk -F'\t' '{ printf "| %s | `%s` |\n", $1, $2 }'
  echo
fi
echo "## Frames"
echo
find "$out/render" -maxdepth 1 \( -name '*.gif' -o -name '*.png' \) 2>/dev/null | sort | while read -r f; do
  rel="${f#"$out"/}"
  echo "- [$rel]($rel)"
done
