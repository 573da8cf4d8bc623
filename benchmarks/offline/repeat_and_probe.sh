# a second repeat run, then the compile probe without and with autotuning
source benchmarks/offline/common.sh
setup || exit 1
bench repeat2 ${RLIM:-230}
left=$(left_of "${TOTAL:-560}")
echo "== probe (limit $left s) at $(el) s"
timeout -k 5 $left python3 -u benchmarks/offline/probe_compile.py > $OUT/probe.log 2>&1
echo "rc=$? at $(el) s"; grep -v "^W0\|^I0" "$OUT/probe.log" | tail -20
