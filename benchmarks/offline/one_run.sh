# one run: env TAG, LIM, GENS (empty: the task's 30)
source benchmarks/offline/common.sh
setup || exit 1
bench "${TAG:-run}" "$(left_of "${LIM:-560}")" ${GENS:+--generations "$GENS"}
echo "call done at $(el) s"
