# one run: env TAG, LIM, GENS (empty: the task's 30)
source benchmarks/offline/common.sh
setup || exit 1
MJXGRIP_BENCH_GENERATIONS=${GENS:-} bench "${TAG:-run}" "$(( ${LIM:-560} - $(el) - 5 ))"
echo "call done at $(el) s"
