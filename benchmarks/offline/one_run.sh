# one run: env TAG, LIM, GENS (empty: the task's 30)
source benchmarks/offline/common.sh
setup || exit 1
MJXGRIP_BENCH_GENERATIONS=${GENS:-} bench "${TAG:-run}" "$(left_of "${LIM:-560}")"
echo "call done at $(el) s"
