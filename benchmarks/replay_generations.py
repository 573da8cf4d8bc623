"""Replay the generations of finished runs (of the default task, or of `--preset`) on one
machine: is a generation's time a function of its designs, or of the machine's state when it ran?

Each run's report folder (`MJXGRIP_BENCH_REPORT` of `benchmarks.run -f workflow_default`) holds
its checkpoint, whose history has every generation's candidates. This evaluates the candidates
of the chosen generations again, with that generation's evaluation key (the same grasps), one
population per call (`optimize.compiled`'s single evaluation, jitted once), the runs taken in
turn within each generation and each round, so that all runs see the same machine. Printed and
written per evaluation: the run, the generation, the replay's seconds, the run's own seconds for
that generation, and how many candidates got the same fitness as in the run (with the first
run's vision state; GPU rollouts are not bit-reproducible). Also written per run: the rank,
among the re-selection's candidates, of the design that the run's re-selection chose.

    python -m benchmarks.replay_generations RUN_DIR [RUN_DIR ...] [--gens 2,10,20,29]
        [--rounds 2] [--out replay.jsonl]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

from benchmarks.common import checkpoint_history
from mjxgrip import api, config, optimize, workflow


def load_history(run_dir: Path, meta: dict) -> dict[str, np.ndarray]:
    """The run's per-generation candidates and fitness from its checkpoint (host arrays with a
    leading generation axis), and its per-generation seconds from optimization.json.

    Raises:
      ValueError: the run is not of the task given (`meta`, `optimize.run_meta`'s).
    """
    if diff := optimize.checkpoint_differences(run_dir / "checkpoint.npz", meta):
        raise ValueError(f"{run_dir} is a run of another task (differs in {diff}): see --preset")
    hist = checkpoint_history(run_dir)
    timing = json.loads((run_dir / "optimization.json").read_text())["timing"]
    return {
        "unit_params": hist[".unit_params"],
        "fitness": hist[".fitness"],
        "seconds": np.asarray(timing["generation_s_this_session"]),
    }


def chosen_rank(
    run_dir: Path, hist: dict[str, np.ndarray], x0: np.ndarray, task: config.TaskSpec
) -> dict | None:
    """Where the re-selection's choice stood among its candidates (the run's best distinct
    designs by fitness, `workflow.best_distinct`): 0 = the initial design, 1 = the
    optimizer's best-so-far. The choice is the candidate whose design is the report's final
    one (fitness alone is ambiguous: equal runtimes and rates tie)."""
    rep = json.loads((run_dir / "report.json").read_text())
    sel = rep.get("final", {}).get("reselection")
    if not sel:
        return None
    out = {"candidates": sel["candidates"], "generation": sel["generation"]}
    if sel["generation"] < 0:
        return {"rank": 0, **out}
    final = rep["final"]["design"]
    units = hist["unit_params"].reshape(-1, hist["unit_params"].shape[-1])
    fit = hist["fitness"].reshape(-1).astype(np.float64)
    for rank, i in enumerate(workflow.best_distinct(units, fit, x0, sel["candidates"] - 1), 1):
        d = workflow._design_dict(workflow._unit_to_design_host(units[i][None], task), task)
        if all(
            np.isclose(d[k], v, rtol=1e-5, atol=1e-6)
            for k, v in final.items()
            if isinstance(v, int | float)
        ):
            return {"rank": rank, **out}
    return {"rank": None, **out}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="report folders of finished runs")
    ap.add_argument("--gens", default="2,5,10,15,20,25,29", help="0-based generations")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("replay.jsonl"))
    ap.add_argument("--preset", default=None, help="the runs' preset (default: the default task)")
    args = ap.parse_args(argv)
    from mjxgrip.cache import enable_compilation_cache

    enable_compilation_cache()
    task = config.load_task(args.preset, [])
    spec = task.optimize
    x0 = workflow.design_to_unit(api.initial_design(task), task)
    names = [n for n, _, _ in workflow._space(task)]
    meta = optimize.run_meta(task, x0, names)  # as run_workflow checks a resumed run
    hists = {p.name: load_history(p, meta) for p in args.runs}
    # the first run's vision state (its runtime model is a measurement, part of the fitness);
    # runs that loaded it from one cache folder share it
    from mjxgrip import cache

    vtask = api.vision_key(task)
    own = cache.load_run_state(args.runs[0] / cache.RUN_FILE, vtask)
    if own is None:
        raise ValueError(f"{args.runs[0] / cache.RUN_FILE} is missing or of another task")
    gens = [int(g) for g in args.gens.split(",")]
    _, evaluate = optimize.compiled(workflow.JointObjective(api.prepare(task, own)), spec)
    with args.out.open("w") as out:
        for p in args.runs:
            row = {"run": p.name, "chosen": chosen_rank(p, hists[p.name], x0, task)}
            print(json.dumps(row), flush=True)
            out.write(json.dumps(row) + "\n")
        # the compile (or the persistent cache's load) and the first executions
        first = next(iter(hists.values()))
        t0 = time.perf_counter()
        jax.block_until_ready(
            evaluate(optimize.run_keys(spec.seed, 0)[1], jax.device_put(first["unit_params"][0]))
        )
        row = {"warmup_s": time.perf_counter() - t0}
        print(json.dumps(row), flush=True)
        out.write(json.dumps(row) + "\n")
        for rnd in range(args.rounds):
            for g in gens:
                k_eval = optimize.run_keys(spec.seed, g)[1]
                for name, h in hists.items():
                    if g >= len(h["unit_params"]):
                        continue
                    t0 = time.perf_counter()
                    fit, _ = evaluate(k_eval, jax.device_put(h["unit_params"][g]))
                    fit = np.asarray(jax.block_until_ready(fit))
                    sec = time.perf_counter() - t0
                    # run_workflow dispatches one generation ahead, and a dispatch returns
                    # shortly before the GPU is done: the interval that ends after generation
                    # g's dispatch, timing[g - 1], is (mostly) generation g's GPU time
                    own = float(h["seconds"][g - 1]) if 2 <= g <= len(h["seconds"]) else None
                    row = {
                        "round": rnd,
                        "generation": g,
                        "run": name,
                        "replay_s": sec,
                        "run_interval_s": own,
                        "same_fitness": int(np.sum(np.isclose(fit, h["fitness"][g], atol=1e-6))),
                        "population": int(fit.shape[0]),
                    }
                    print(json.dumps(row), flush=True)
                    out.write(json.dumps(row) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
