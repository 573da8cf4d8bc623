"""The `mjxgrip` command's front door and edges: a fast --help, one-line errors for bad input,
nothing written into a run folder before its resume is known to be valid, Ctrl-C."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import jax
import numpy as np
import pytest

import mjxgrip
from mjxgrip import cli, config, configdoc, optimize, workflow

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu", "MJXGRIP_CACHE_DIR": "off"}


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


# ---------------------------------------------------------------------------------------------
# The front door


def test_cli_and_package_import_no_jax_and_version_is_fast():
    code = (
        "import sys, time; t = time.perf_counter(); import mjxgrip, mjxgrip.cli; "
        "heavy = [m for m in ('jax', 'mujoco', 'numpy', 'cv2') if m in sys.modules]; "
        "assert not heavy, heavy; print(time.perf_counter() - t)"
    )
    out = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    t0 = time.perf_counter()
    res = subprocess.run(
        [sys.executable, "-m", "mjxgrip.cli", "--version"], env=ENV, capture_output=True, text=True
    )
    wall = time.perf_counter() - t0
    assert res.returncode == 0 and res.stdout.strip() == f"mjxgrip {mjxgrip.__version__}"
    assert wall < 5.0, wall  # about 0.2 s; the bound leaves room for a loaded CI machine


def test_lazy_package_keeps_its_public_names():
    assert mjxgrip.evaluate_batch.__module__ == "mjxgrip.api"
    assert mjxgrip.FingerParams._fields[0] == "length" and "force" in mjxgrip.PARAM_BOUNDS
    assert mjxgrip.api.__name__ == "mjxgrip.api"
    assert set(mjxgrip.__all__) <= set(dir(mjxgrip))
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        mjxgrip.nope  # noqa: B018


def test_unexpected_errors_keep_their_traceback_under_verbose(monkeypatch, capsys):
    def broken(args):
        raise ValueError("a bug\nwith a second line")

    monkeypatch.setattr(cli, "cmd_config", broken)
    assert cli.main(["config"]) == 2
    err = _one_error_line(capsys)
    assert "unexpected error: ValueError: a bug" in err and "-v" in err
    assert cli.main(["config", "-v"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and "in broken" in err
    # bad input stays one line, -v or not
    assert cli.main(["-v", "align", "--set", "finger.nope=1"]) == 2
    assert "unknown key finger.nope" in _one_error_line(capsys)


def test_config_command_round_trips_with_generated_docs(tmp_path, capsys):
    args = ["smoke", "--set", "finger.force_n=12.5", "--set", "optimize.finger_ranges=[]"]
    assert cli.main(["config", *args]) == 0
    text = capsys.readouterr().out
    f = tmp_path / "resolved.toml"
    f.write_text(text)
    assert config.load_task(f) == config.load_task(args[0], ["finger.force_n=12.5"])
    lines = text.splitlines()
    # every key is preceded by its comment; units, ranges and meanings come from the source
    keys = [i for i, line in enumerate(lines) if " = " in line and not line.startswith("#")]
    assert len(keys) == sum(len(v) for v in config.task_to_dict(config.TaskSpec()).values())
    assert all(lines[i - 1].startswith("#") for i in keys)
    by_key = {lines[i].split(" = ")[0]: lines[i - 1] for i in keys}
    assert by_key["timestep_s"] == "# unit s | allowed [0.0001, 0.0015]"
    assert "unit N" in by_key["force_n"] and "[0, 200]" in by_key["force_n"]
    assert "gripping force" in by_key["force_n"]  # geometry.FingerParams' docstring
    assert "allowed one of ['m', 'mm', 'in'] | units of the mesh file" in by_key["units"]
    assert "[2 * timestep_s, 1.0]" in by_key["contact_timeconst_s"]


def test_generated_ranges_are_the_checks():
    """Each literal range `mjxgrip config` states is the one load_task enforces: a value just
    outside it is refused naming the key."""
    docs = configdoc.key_docs()
    task, checked = config.TaskSpec(), 0
    for section, keys in docs.items():
        for key, doc in keys.items():
            if doc.bounds is None:  # a choice, or a bound that depends on another key
                continue
            lo, hi = doc.bounds
            step = 1 if isinstance(getattr(getattr(task, section), key), int) else None
            for value in (lo - (step or max(abs(lo), 1.0) * 1e-3), hi + (step or abs(hi) * 1e-3)):
                with pytest.raises(config.ConfigError, match=rf"{section}\.{key} = "):
                    config.load_task(None, [f"{section}.{key}={value!r}"])
            checked += 1
    assert checked > 90  # of the 138 keys


# ---------------------------------------------------------------------------------------------
# --out


@pytest.mark.parametrize("command", ["align", "vision", "run"])
def test_out_that_is_a_file_or_not_writable_is_refused_before_any_work(command, tmp_path, capsys):
    f = tmp_path / "a_file"
    f.write_text("x")
    assert cli.main([command, "smoke", "--quiet", "--out", str(f)]) == 2
    assert "is a file, not a folder" in _one_error_line(capsys)
    assert f.read_text() == "x"
    # a folder nobody may write into, root included (sysfs)
    assert cli.main([command, "smoke", "--quiet", "--out", "/sys/mjxgrip-out"]) == 2
    assert "/sys/mjxgrip-out" in _one_error_line(capsys)


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_out_folder_is_refused(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir(mode=0o555)
    assert cli.main(["align", "smoke", "--out", str(ro)]) == 2
    assert "is not writable" in _one_error_line(capsys)


def test_calibrate_out_that_is_a_folder_is_refused(tmp_path, capsys):
    img = tmp_path / "board.png"
    img.write_bytes(b"not read")
    args = ["calibrate", str(img), "--board", "9x6", "--square-mm", "25", "--out", str(tmp_path)]
    assert cli.main(args) == 2
    assert "is a folder, not a file" in _one_error_line(capsys)


# ---------------------------------------------------------------------------------------------
# --resume: nothing is written before it is known to be valid


@pytest.fixture(scope="module")
def smoke():
    return config.load_task("smoke")


def _run_checkpoint(task, path):
    """A checkpoint as `mjxgrip run` writes it for `task` (its generation 0 state)."""
    init = mjxgrip.initial_design(task)
    x0 = workflow.design_to_unit(init, task)
    names = [n for n, _, _ in workflow.space(task)]
    state = optimize.init_state(jax.random.key(0), x0, spec=task.optimize)
    optimize.save_checkpoint(path, state, [], meta=optimize.run_meta(task, x0, names))


def _folder(tmp_path, checkpoint: bytes | None, state=b"PK\x03\x04 the run's own vision state"):
    out = tmp_path / "run"
    out.mkdir()
    if checkpoint is not None:
        (out / "checkpoint.npz").write_bytes(checkpoint)
    (out / "vision_state.npz").write_bytes(state)
    return out


def _unchanged(out: Path, before: dict[str, bytes]) -> None:
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_resume_without_a_checkpoint_is_an_error(tmp_path, capsys):
    out = tmp_path / "empty"
    assert cli.main(["run", "smoke", "--quiet", "--resume", "--out", str(out)]) == 2
    assert "nothing to resume" in _one_error_line(capsys)
    assert not out.exists()
    out.mkdir()
    assert cli.main(["run", "smoke", "--quiet", "--resume", "--out", str(out)]) == 2
    assert "checkpoint.npz does not exist" in _one_error_line(capsys)
    assert list(out.iterdir()) == []


def _truncated(tmp_path) -> bytes:
    np.savez(tmp_path / "whole.npz", header=np.asarray("{}"), state_000=np.zeros(1000))
    data = (tmp_path / "whole.npz").read_bytes()
    return data[: len(data) // 2]


def _foreign(tmp_path) -> bytes:
    np.savez(tmp_path / "other.npz", weights=np.ones(3))
    return (tmp_path / "other.npz").read_bytes()


def _bad_header(tmp_path) -> bytes:
    np.savez(tmp_path / "bad.npz", header=np.asarray("{not json"))
    return (tmp_path / "bad.npz").read_bytes()


@pytest.mark.parametrize(
    "make,match",
    [
        (
            lambda p: os.urandom(4096),
            r"not an .npz archive \(it does not start with a zip header\)",
        ),
        (lambda p: b"", r"not an .npz archive \(it is empty\)"),
        (_truncated, r"truncated or corrupted \(BadZipFile"),
        (_foreign, r"has no 'header' entry"),
        (_bad_header, r"unreadable header"),
    ],
)
def test_corrupted_truncated_or_foreign_checkpoint_is_one_clear_line(tmp_path, capsys, make, match):
    out = _folder(tmp_path, make(tmp_path))
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    with pytest.raises(config.InputError, match=match):
        optimize.checkpoint_differences(out / "checkpoint.npz", {})
    assert cli.main(["run", "smoke", "--quiet", "--resume", "--out", str(out)]) == 2
    err = _one_error_line(capsys)
    assert f"checkpoint {out / 'checkpoint.npz'}" in err and "pickle" not in err
    _unchanged(out, before)


def test_truncated_member_is_one_clear_line(tmp_path):
    """A zip whose directory is whole but whose compressed member is cut (EOFError/zlib)."""
    path = tmp_path / "c.npz"
    np.savez_compressed(path, header=np.asarray("{}"), state_000=np.arange(100_000.0))
    with zipfile.ZipFile(path) as z:
        info = z.getinfo("state_000.npy")
    data = bytearray(path.read_bytes())
    start = info.header_offset + 30 + len(info.filename) + 8
    data[start : start + 2000] = os.urandom(2000)
    path.write_bytes(bytes(data))
    with pytest.raises(config.InputError, match=r"checkpoint .* truncated or corrupted"):
        optimize._read_checkpoint(path)


def test_failed_resume_with_another_config_writes_nothing(smoke, tmp_path, capsys):
    out = _folder(tmp_path, None)
    _run_checkpoint(smoke, out / "checkpoint.npz")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    args = ["run", "smoke", "--quiet", "--resume", "--out", str(out)]
    t0 = time.perf_counter()
    assert cli.main([*args, "--set", "optimize.seed=7"]) == 2
    assert "differs in ['optimize.seed']" in _one_error_line(capsys)
    assert time.perf_counter() - t0 < 10  # refused before the task's preparation
    _unchanged(out, before)
    # the same config, but the run's vision state is corrupted: refused, not replaced
    assert cli.main(args) == 2
    err = _one_error_line(capsys)
    assert "vision state" in err and "truncated or corrupted" in err and "remove it" in err
    _unchanged(out, before)


# ---------------------------------------------------------------------------------------------
# Ctrl-C


def test_ctrl_c_is_one_line_naming_the_checkpoint(tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    out.mkdir()

    def interrupted(args):
        (out / "checkpoint.npz").write_bytes(b"PK")
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "cmd_run", interrupted)
    assert cli.main(["run", "--out", str(out)]) == cli.EXIT_INTERRUPTED
    err = _one_error_line(capsys)
    assert "interrupted (Ctrl-C)" in err and "--resume" in err and str(out) in err


def test_ctrl_c_inside_a_host_callback_is_still_an_interrupt(tmp_path, monkeypatch, capsys):
    """A real SIGINT, raised in code that wraps it into another error (as JAX does with an
    exception in a host callback: the C MuJoCo rollouts)."""

    def wrapped(args):
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(5)
        except KeyboardInterrupt as e:
            raise RuntimeError("INTERNAL: CpuCallback error\nTraceback ...") from e
        raise AssertionError("no interrupt")

    monkeypatch.setattr(cli, "cmd_run", wrapped)
    assert cli.main(["run", "--out", str(tmp_path / "none")]) == cli.EXIT_INTERRUPTED
    err = _one_error_line(capsys)
    assert "interrupted (Ctrl-C); no generation had finished" in err
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored


@pytest.mark.slow
def test_sigint_during_mjxgrip_run_stops_with_a_resumable_checkpoint(tmp_path):
    """The console script on the smoke task (about a minute on 2 cores to its first
    checkpoint): SIGINT after the first generation stops it within the grace time, in one
    line, and the checkpoint resumes."""
    out = tmp_path / "run"
    sets = ["finger.cutdepth_mm=0.0", "vision.theta_step_deg=20.0", "optimize.num_generations=50"]
    cmd = [sys.executable, "-c", "from mjxgrip.cli import entry; entry()", "run", "smoke"]
    cmd += ["--quiet", "--out", str(out), *[a for s in sets for a in ("--set", s)]]
    p = subprocess.Popen(cmd, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    while not (out / "checkpoint.npz").exists():
        assert p.poll() is None, p.communicate()
        time.sleep(0.1)
    t0 = time.perf_counter()
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert time.perf_counter() - t0 < cli.INTERRUPT_GRACE_S + 1.5
    assert p.returncode == cli.EXIT_INTERRUPTED, err
    assert len(err.strip().splitlines()) == 1 and "--resume" in err, err
    header, _ = optimize._read_checkpoint(out / "checkpoint.npz")
    assert header["generation"] >= 1
