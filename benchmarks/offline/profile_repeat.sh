# setup, a 1-generation warm-up (fills every cache), then a repeat run with the main thread's
# stack sampled (--stacks) and the GPU's utilization logged every 250 ms
source benchmarks/offline/common.sh
git log --oneline -1 2>/dev/null
setup || exit 1
TOTAL=${TOTAL:-560}; WLIM1=${WLIM1:-220}
bench warm1 "$WLIM1" --generations 1
rm -rf "$OUT/warm1_report"
nvidia-smi --query-gpu=timestamp,utilization.gpu,memory.used --format=csv,noheader -lms 250 \
  > "$OUT/smi.csv" &
smi=$!
left=$(left_of "$TOTAL")
[ "$left" -gt 150 ] && bench repeat "$left" --stacks "$OUT/stacks.txt"
kill $smi
# one file for the report folder (a call brings back few files)
[ -d "$OUT/repeat_report" ] && tar -czf "$OUT/repeat_report.tgz" -C "$OUT" repeat_report \
  && rm -rf "$OUT/repeat_report"
echo "call done at $(el) s"
