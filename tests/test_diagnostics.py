"""`mjxgrip check` and its library (mjxgrip.diagnostics) on a tiny synthetic run folder: a
report and a checkpoint written by `optimize.save_checkpoint`, no rollout."""

from __future__ import annotations

import json
from typing import NamedTuple

import numpy as np
import pytest

from mjxgrip import cli, diagnostics, optimize
from mjxgrip.config import InputError, TaskSpec, task_to_dict

NUM_GENERATIONS, POP = 2, 4


class _State(NamedTuple):
    """A stand-in OptState: save_checkpoint needs a pytree with a generation."""

    generation: np.ndarray


def _run_folder(tmp_path):
    task = TaskSpec()
    n = len(task.optimize.finger_params) + 1  # the rotation step last
    rng = np.random.default_rng(0)
    i_force = task.optimize.finger_params.index("force")
    history = []
    for g in range(NUM_GENERATIONS):
        unit = rng.uniform(size=(POP, n)).astype(np.float32)
        aux = {
            # failures rise with the force coordinate, alignment falls: the order is checkable
            "sim_failure_rate": unit[:, i_force].copy(),
            "alignment_rate": 1.0 - unit[:, i_force],
        }
        history.append(
            optimize.GenerationRecord(
                np.int32(g),
                unit,
                rng.uniform(size=POP).astype(np.float32),
                aux,
                np.float32(0.0),
                unit[0],
                unit.mean(0),
                np.float32(0.1),
            )
        )
    optimize.save_checkpoint(
        tmp_path / optimize.CHECKPOINT_FILE, _State(np.int32(NUM_GENERATIONS)), history, meta={}
    )
    (tmp_path / diagnostics.REPORT_FILE).write_text(json.dumps({"config": task_to_dict(task)}))
    return history, i_force


def test_checkpoint_history_and_sim_failures_by_force(tmp_path):
    history, i_force = _run_folder(tmp_path)
    hist = diagnostics.checkpoint_history(tmp_path)
    assert hist[".unit_params"].shape == (NUM_GENERATIONS, POP, history[0].unit_params.shape[1])
    np.testing.assert_array_equal(hist[".fitness"][1], history[1].fitness)
    rec = diagnostics.sim_failures_by_force(tmp_path)
    assert rec["name"] == "sim_failures_by_force" and rec["candidates"] == NUM_GENERATIONS * POP
    assert rec["force_n"] == sorted(rec["force_n"])
    want = np.sort(np.concatenate([h.unit_params[:, i_force] for h in history])).round(4)
    np.testing.assert_allclose(rec["sim_failure_rate"], want, atol=1e-4)
    np.testing.assert_allclose(rec["alignment_rate"], 1.0 - want, atol=1e-4)
    json.dumps(rec)  # JSON-able as written


def test_a_folder_that_is_not_a_run_is_one_line(tmp_path, capsys):
    with pytest.raises(InputError, match="not the folder of a finished"):
        diagnostics.read_report(tmp_path)
    assert cli.main(["check", "sim-failures", str(tmp_path / "missing")]) == 2
    assert "run folder" in capsys.readouterr().err
    (tmp_path / diagnostics.REPORT_FILE).write_text("{}")
    assert cli.main(["check", "iterations", str(tmp_path)]) == 2
    assert "checkpoint" in capsys.readouterr().err
