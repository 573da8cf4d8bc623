# Sourced by the scripts here, on an offline GPU machine, from the repository root (see
# README.md): installs mujoco, mujoco-mjx, trimesh, evosax and Warp into /tmp from local files,
# and defines `bench TAG LIMIT`, one run of the default task's workflow benchmark.
set -u
S0=$(date +%s)
el() { echo $(( $(date +%s) - S0 )); }
# left_of TOTAL: the seconds left of a TOTAL-second call, less a 5 s margin for the transfer
left_of() { echo $(( $1 - $(el) - 5 )); }
: "${OUT:=$PWD/out}"; mkdir -p "$OUT"
export PYTHONPATH=/tmp/site:/tmp/warpsite:$PWD
export WARP_CACHE_PATH=/tmp/wc MJXGRIP_CACHE_DIR=${MJXGRIP_CACHE_DIR:-/tmp/mjc} PYTHONFAULTHANDLER=1
# mjxgrip.kernels and mjxgrip.configs are the top-level kernels/ and configs/ folders
# (pyproject's package-dir); from the tree:
[ -e mjxgrip/kernels ] || ln -s ../kernels mjxgrip/kernels
[ -e mjxgrip/configs ] || ln -s ../configs mjxgrip/configs
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader  # the card, for RESULTS.md
setup() {
  if [ -f /tmp/setup.ok ]; then echo "setup: already done"; return 0; fi
  mkdir -p /tmp/wp /tmp/whl /tmp/warpsite
  if [ -d .g2 ]; then cp .g2/part_* /tmp/wp/ && cp .g2/*.whl /tmp/whl/; fi
  ls /tmp/wp
  [ "$(ls /tmp/wp | wc -l)" = 4 ] || { echo "setup: Warp parts missing (machine replaced?)"; return 1; }
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
    --target /tmp/site /tmp/whl/*.whl 2>&1 | grep -v WARNING
  cat /tmp/wp/part_* | xz -d | tar -x -C /tmp/warpsite || return 1
  python3 -c "import mujoco, mujoco.mjx, warp, evosax, trimesh, mjxgrip; print('setup ok', mujoco.__version__, warp.__version__)" || return 1
  touch /tmp/setup.ok; echo "setup done at $(el) s"
}
# bench TAG LIMIT [FLAGS...]: the default task's workflow benchmark, log and records under $OUT;
# FLAGS are benchmarks.run's (e.g. --generations 1, --stacks FILE). A tree from before the
# runner had flags (no benchmarks/suite.py, e.g. an old baseline) gets them as its environment
# knobs (MJXGRIP_BENCH_GENERATIONS, _STACKS, _REPORT) instead.
bench() {
  local tag=$1 lim=$2; shift 2
  echo "== $tag (limit ${lim} s) at $(el) s, $(date -u +%H:%M:%S)"
  local cmd=(python3 -u -m benchmarks.run -f workflow_default --size full --out "$OUT/$tag.jsonl")
  if [ -f benchmarks/suite.py ]; then
    timeout -k 5 "$lim" "${cmd[@]}" --keep-report "$OUT/${tag}_report" "$@" \
      > "$OUT/$tag.log" 2>&1
  else
    local gens="" stacks=""
    while [ $# -gt 0 ]; do
      case $1 in --generations) gens=$2 ;; --stacks) stacks=$2 ;; esac; shift 2
    done
    MJXGRIP_BENCH_REPORT=$OUT/${tag}_report MJXGRIP_BENCH_GENERATIONS=$gens \
      MJXGRIP_BENCH_STACKS=$stacks timeout -k 5 "$lim" "${cmd[@]}" > "$OUT/$tag.log" 2>&1
  fi
  local rc=$?
  echo "rc=$rc at $(el) s"
  grep -E "wall|total|generation 1 |answer|YES|NO" "$OUT/$tag.log" | tail -6
  tail -4 "$OUT/$tag.log"
  return $rc
}
