# Side by side on one machine: setup, a 1-generation warm-up of this tree (once per machine),
# then repeat runs (every cache warm) of a baseline tree and of this tree, in the order SEQ
# gives (by default PAIRS pairs, the baseline's run first). BASE: a folder with another
# version's mjxgrip/, configs/, kernels/ and benchmark files (README.md says how to make it).
# STACKS=1: sample the main thread (--stacks) in this tree's run newFIRST.
# The GPU's clocks, power, temperature and throttle reasons are logged every second
# (clocks_*.csv). Each run's checkpoint and JSON reports are kept (RUN_kept/, and in /tmp/rep/RUN
# for a later call on the same machine); REPLAY="new1 new2": then replay those runs'
# generations (`mjxgrip check replay`, GENS, ROUNDS) in the time left.
# Everything comes back in one file, runs.tgz.
source benchmarks/offline/common.sh
git log --oneline -1 2>/dev/null
setup || exit 1
TOTAL=${TOTAL:-590}; PAIRS=${PAIRS:-1}; FIRST=${FIRST:-1}
[ -n "${SEQ:-}" ] || : "${BASE:?BASE names the baseline tree}"
nvidia-smi --query-gpu=timestamp,clocks.sm,clocks.mem,power.draw,temperature.gpu,clocks_throttle_reasons.active,utilization.gpu \
  --format=csv,noheader -lms 1000 > "$OUT/clocks_$(date -u +%H%M%S).csv" &
smi=$!
# keep TAG: a run's checkpoint and JSON reports, for the replay (the rest of its report goes)
keep() {
  local d=$OUT/${1}_report
  [ -d "$d" ] || return 0
  mkdir -p "/tmp/rep/$1" "$OUT/${1}_kept"
  cp "$d"/checkpoint.npz "$d"/*.json "$d"/vision_state.npz "/tmp/rep/$1/" 2>/dev/null
  cp "$d"/checkpoint.npz "$d"/*.json "$OUT/${1}_kept/" 2>/dev/null
}
if [ ! -f /tmp/warm.ok ]; then
  bench warm1 "${WLIM1:-220}" --generations 1 && touch /tmp/warm.ok
fi
base_bench() {
  ( cd "$BASE" || exit 1
    [ -e mjxgrip/kernels ] || ln -s ../kernels mjxgrip/kernels
    [ -e mjxgrip/configs ] || ln -s ../configs mjxgrip/configs
    export PYTHONPATH=/tmp/site:/tmp/warpsite:$PWD
    bench "$@" )
}
# SEQ: the runs in order, e.g. "new2 new3 base2" (base*: the baseline tree; others: this tree);
# by default PAIRS pairs "baseI newI" from I = FIRST. A run starts only if its limit is left.
SEQ=${SEQ:-$(for i in $(seq "$FIRST" $((FIRST + PAIRS - 1))); do printf 'base%s new%s ' "$i" "$i"; done)}
for tag in $SEQ; do
  left=$(left_of "$TOTAL")
  case $tag in
    base*) [ "$left" -gt 200 ] || break; base_bench "$tag" "$left" ;;
    *)
      [ "$left" -gt 190 ] || break
      if [ "${STACKS:-0}" = 1 ] && [ "$tag" = "new$FIRST" ]; then
        bench "$tag" "$left" --stacks "$OUT/stacks_$tag.txt"
      else
        bench "$tag" "$left"
      fi ;;
  esac
  keep "$tag"
done
if [ -n "${REPLAY:-}" ]; then
  left=$(left_of "$TOTAL")
  echo "== replay of ${REPLAY} (limit ${left} s) at $(el) s"
  dirs=$(for t in $REPLAY; do printf '/tmp/rep/%s ' "$t"; done)
  timeout -k 5 "$left" python3 -u -m mjxgrip.cli check replay $dirs \
    --gens "${GENS:-2,5,10,15,20,25,29}" --rounds "${ROUNDS:-1}" --out "$OUT/replay.jsonl" \
    > "$OUT/replay.log" 2>&1
  echo "replay rc=$? at $(el) s"; tail -5 "$OUT/replay.log"
fi
kill $smi
python3 - "$OUT" <<'PY'
import json, pathlib, sys
for f in sorted(pathlib.Path(sys.argv[1]).glob("*.jsonl")):
    for line in f.read_text().splitlines():
        r = json.loads(line)
        if "wall_s" not in r:
            continue  # the replay's rows
        keys = ("wall_s", "task_preparation_s", "initial_evaluation_s", "first_generation_s",
                "generation_s", "reselection_s", "final_evaluation_s", "figures_and_report_s",
                "final_theta_step_deg", "final_compensation_pooled")
        print(f.stem, " ".join(f"{k[:-2] if k.endswith('_s') else k}={r[k]:.4g}" for k in keys))
PY
rm -rf "$OUT"/*_report
tar -czf /tmp/runs.tgz -C "$OUT" . && rm -rf "$OUT"/* && mv /tmp/runs.tgz "$OUT/"
echo "call done at $(el) s"
