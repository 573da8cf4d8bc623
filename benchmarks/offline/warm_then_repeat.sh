# setup, a 1-generation warm-up (fills every cache), then the repeat run (the bar)
source benchmarks/offline/common.sh
git log --oneline -1 2>/dev/null
setup || exit 1
TOTAL=${TOTAL:-560}; WLIM1=${WLIM1:-220}
bench warm1 "$WLIM1" --generations 1
left=$(left_of "$TOTAL")
[ "$left" -gt 150 ] && bench repeat "$left"
echo "call done at $(el) s"
