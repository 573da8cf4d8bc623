"""The `mjxgrip` command.

  mjxgrip run       [CONFIG] [--set k=v ...] [--out DIR] [--resume]   the paper's whole workflow
  mjxgrip align     [CONFIG] [--set k=v ...] [--out DIR]              finger alignment capability
  mjxgrip vision    [CONFIG] [--set k=v ...] [--out DIR]              vision error vs quantization
  mjxgrip locate    IMAGE [CONFIG] [--set k=v ...] [--out DIR]        pose of the part in a photo
                    + verdict found (exit 0) / not_found (exit 3) / ambiguous (exit 4)
  mjxgrip calibrate IMAGES... --board COLSxROWS --square-mm S [--out FILE]
  mjxgrip config    [CONFIG] [--set k=v ...]                        the resolved task as TOML
  mjxgrip check     sim-failures|convergence|replay|iterations RUN_DIR... [--out FILE]
                    diagnostics of a finished run's folder, one JSON line per record
  mjxgrip show      RUN_DIR [--pert DX,DY,DTHETA] [--out DIR]       picture + clip of one grasp
                    of an align folder (metrics.json) or a run folder (final_design.toml)

CONFIG is a TOML file of overrides (or a built-in preset name: default, smoke, quick, cluster);
`--set section.key=value` overrides on top. Unknown keys are rejected. `mjxgrip config` lists
every key with its unit, allowed range and meaning.

Exit codes: 0 success (locate: part found), 2 bad input or config, 3 locate: part not found,
4 locate: ambiguous (the pose and its near-symmetric alternative score alike). Bad input (a
config, a file, an option) is reported in one line; an unexpected error too, with its traceback
under -v/--verbose.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import Any

# Only the standard library and mjxgrip's light modules here (config, files): `mjxgrip --help`
# and `--version` must not import JAX or MuJoCo; each command imports what it runs.
from mjxgrip import __version__
from mjxgrip.config import ConfigError, InputError, load_task
from mjxgrip.files import check_writable_dir, check_writable_file

# exit status of a run stopped by Ctrl-C (128 + SIGINT), as shells report it
EXIT_INTERRUPTED = 130
# after Ctrl-C, the console script ends the process if the command has not stopped by then
INTERRUPT_GRACE_S = 2.0


def _task(args):
    return load_task(args.config, args.set or ())


def _add_verbose(p: argparse.ArgumentParser, default: Any) -> None:
    p.add_argument(
        "-v",
        "--verbose",
        action="store_true",
        default=default,
        help="show the traceback of an unexpected error",
    )


def _add_config(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", nargs="?", default=None, help="TOML overrides or a preset name")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override")
    _add_verbose(p, argparse.SUPPRESS)


def _add_common(p: argparse.ArgumentParser, out_default: str) -> None:
    _add_config(p)
    p.add_argument("--out", default=out_default, help=f"output folder (default {out_default})")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _print_summary(title: str, data: dict, keys) -> None:
    print(f"\n{title}")
    for k in keys:
        if k in data:
            print(f"  {k}: {json.dumps(data[k])}")


def cmd_align(args) -> int:
    from mjxgrip.align import align_report  # heavy: lazy (jax, mujoco; `--help` stays fast)

    task = _task(args)
    check_writable_dir(args.out, "--out")
    m = align_report(task, Path(args.out), progress=not args.quiet)
    _print_summary(
        f"alignment capability -> {args.out}",
        m,
        [
            "engine",
            "num_grasps",
            "success_rate",
            "alignment_rate",
            "variance_alignment",
            "capability_box",
            "status_counts",
        ],
    )
    return 0


def cmd_vision(args) -> int:
    from mjxgrip.vision import vision_report  # heavy: lazy (`--help` stays fast)

    task = _task(args)
    check_writable_dir(args.out, "--out")
    vision_report(task, Path(args.out), progress=not args.quiet)
    print(f"vision report -> {args.out}")
    return 0


EXIT_NOT_FOUND = 3
EXIT_AMBIGUOUS = 4
_LOCATE_EXIT = {"found": 0, "not_found": EXIT_NOT_FOUND, "ambiguous": EXIT_AMBIGUOUS}
_LOCATE_EPILOG = f"""verdicts and exit codes:
  found      (exit 0)  the score beats the calibrated part-free threshold and the pose beats its
                       near-symmetric alternative (theta + vision.symmetry_deg) by the margin
  not_found  (exit {EXIT_NOT_FOUND})  no part: the score is within what part-free images of this
                       camera and table reach (vision.verdict_false_alarm)
  ambiguous  (exit {EXIT_AMBIGUOUS})  a part, but the pose and its symmetric alternative score alike
  bad input  (exit 2)  no such file, a directory, unreadable, not an image, wrong size
The JSON (stdout and OUT/<stem>_locate.json) holds the verdict, pose, scores and thresholds."""


def cmd_locate(args) -> int:
    from mjxgrip.vision import locate_report  # heavy: lazy (`--help` stays fast)

    task = _task(args)
    image = Path(args.image)
    if image.is_dir():
        raise InputError(f"image {args.image!r} is a directory, not an image file")
    if not image.is_file():
        raise InputError(f"image not found: {args.image}")
    check_writable_dir(args.out, "--out")
    res = locate_report(args.image, task, Path(args.out))
    print(json.dumps(res, indent=2, default=str))
    return _LOCATE_EXIT[res["verdict"]]


def cmd_calibrate(args) -> int:
    from mjxgrip.vision import calibrate_cli  # heavy: lazy (`--help` stays fast)

    try:
        cols, rows = (int(v) for v in args.board.lower().split("x"))
    except ValueError:
        raise ConfigError(
            f"--board {args.board!r} must look like COLSxROWS (inner corners)"
        ) from None
    check_writable_file(args.out, "--out")
    res = calibrate_cli(
        args.images, board_cols=cols, board_rows=rows, square_mm=args.square_mm, out_path=args.out
    )
    print(json.dumps(res, indent=2, default=str))
    return 0


def cmd_run(args) -> int:
    from mjxgrip.cache import enable_compilation_cache  # heavy: lazy (`--help` stays fast)
    from mjxgrip.parallel import initialize_distributed  # heavy: lazy (`--help` stays fast)
    from mjxgrip.pipeline import run  # heavy: lazy (jax, mujoco; `--help` stays fast)

    task = _task(args)
    # a resumed run's folder must exist (and hold its checkpoint: `run` checks before it writes)
    check_writable_dir(args.out, "--out", create=not args.resume)
    # a repeated run loads its compiled XLA programs (before the first compile of the process)
    enable_compilation_cache()
    initialize_distributed(task.parallel)  # several processes (SLURM, Open MPI); else a no-op
    res = run(
        task,
        Path(args.out),
        resume=args.resume,
        progress=not args.quiet,
        preset_given=args.config is not None or bool(args.set),
    )
    print(res["summary_text"])
    return 0


def parse_perturbation(text: str) -> tuple[float, float, float]:
    """`--pert DX,DY,DTHETA` (mm, mm, deg) -> (dx_m, dy_m, dtheta_rad)."""
    import math

    parts = [t.strip() for t in text.split(",")]
    try:
        dx, dy, dt = (float(t) for t in parts)
    except ValueError:
        raise InputError(
            f"--pert {text!r} must be three numbers DX,DY,DTHETA (mm, mm, deg), e.g. 1.5,0,-4"
        ) from None
    if not all(math.isfinite(v) for v in (dx, dy, dt)):
        raise InputError(f"--pert {text!r}: the numbers must be finite")
    return dx * 1e-3, dy * 1e-3, math.radians(dt)


def cmd_show(args) -> int:
    from mjxgrip.align import show_report  # heavy: lazy (jax, mujoco; `--help` stays fast)

    pert = parse_perturbation(args.pert)
    if not Path(args.run_dir).is_dir():
        raise InputError(f"RUN_DIR {args.run_dir!r} is not a folder")
    if args.out is not None:
        check_writable_dir(args.out, "--out")
    res = show_report(args.run_dir, pert, args.out)
    print(json.dumps(res, indent=2))
    return 0


def cmd_config(args) -> int:
    from mjxgrip.configdoc import task_to_toml  # heavy: lazy (`--help` stays fast)

    sys.stdout.write(task_to_toml(_task(args)))
    return 0


def _emit(records, out: str | None) -> None:
    """Print each record as a JSON line, and append it to `out` (JSONL) when given."""
    f = open(out, "a") if out else None  # noqa: SIM115 - closed below, written as records come
    try:
        for rec in records:
            line = json.dumps(rec, default=str)
            print(line, flush=True)
            if f is not None:
                f.write(line + "\n")
                f.flush()
    finally:
        if f is not None:
            f.close()


def cmd_check(args) -> int:
    from mjxgrip import diagnostics

    if args.out:
        check_writable_file(args.out, "--out")
    if args.check == "sim-failures":
        records = diagnostics.sim_failures(args.run)
    elif args.check == "convergence":
        records = diagnostics.convergence(args.run)
    elif args.check == "replay":
        try:
            gens = [int(g) for g in args.gens.split(",") if g.strip()]
        except ValueError:
            raise InputError(f"--gens {args.gens!r} must be a comma list of integers") from None
        records = diagnostics.replay(args.runs, gens, rounds=args.rounds, preset=args.preset)
    else:
        records = [diagnostics.failure_iterations(args.run, args.generation)]
    _emit(records, args.out)
    return 0


_CHECKS = {
    "sim-failures": "where the run's simulation failures come from (C MuJoCo, finer time steps)",
    "convergence": "are the initial and final answers converged in the time step? (C MuJoCo)",
    "replay": "evaluate chosen generations of finished runs again: time and same fitness",
    "iterations": "which rollouts set MuJoCo Warp's solver iterations (needs Warp)",
}


def _add_check(sub) -> None:
    ch = sub.add_parser("check", help="diagnostics of a finished `mjxgrip run` folder")
    kinds = ch.add_subparsers(dest="check", required=True, metavar="CHECK")
    for name, text in _CHECKS.items():
        k = kinds.add_parser(name, help=text, description=text)
        if name == "replay":
            k.add_argument("runs", nargs="+", metavar="RUN_DIR", help="finished runs of one task")
            k.add_argument("--gens", default="2,5,10,15,20,25,29", help="0-based generations")
            k.add_argument("--rounds", type=int, default=2)
            k.add_argument("--preset", default=None, help="the runs' preset (default: default)")
        else:
            k.add_argument("run", metavar="RUN_DIR", help="a `mjxgrip run` output folder")
        if name == "iterations":
            k.add_argument("--generation", type=int, default=None, help="default: the worst")
        k.add_argument("--out", default=None, help="also append the records to this JSONL file")
        _add_verbose(k, argparse.SUPPRESS)
        k.set_defaults(fn=cmd_check)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mjxgrip", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--version", action="version", version=f"mjxgrip {__version__}")
    _add_verbose(p, False)
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="evaluate, decide 'can compensate?', optimize, report")
    _add_common(r, "mjxgrip_run")
    r.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.npz")
    r.set_defaults(fn=cmd_run)
    a = sub.add_parser("align", help="alignment capability of a finger over a perturbation grid")
    _add_common(a, "mjxgrip_align")
    a.set_defaults(fn=cmd_align)
    v = sub.add_parser("vision", help="vision error and runtime against the rotation quantization")
    _add_common(v, "mjxgrip_vision")
    v.set_defaults(fn=cmd_vision)
    loc = sub.add_parser(
        "locate",
        help="estimate the part's pose in a photo, with a found / not_found / ambiguous verdict",
        epilog=_LOCATE_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    loc.add_argument("image", help="one photo (PNG, JPEG, ...) of the calibrated camera's size")
    _add_common(loc, "mjxgrip_locate")
    loc.set_defaults(fn=cmd_locate)
    c = sub.add_parser("calibrate", help="camera calibration from checkerboard images")
    c.add_argument("images", nargs="+")
    c.add_argument("--board", required=True, help="inner corners, COLSxROWS, e.g. 9x6")
    c.add_argument("--square-mm", type=float, required=True)
    c.add_argument("--out", default="camera.toml", help="TOML file for the [vision] keys")
    _add_verbose(c, argparse.SUPPRESS)
    c.set_defaults(fn=cmd_calibrate)
    sh = sub.add_parser(
        "show",
        help="render one grasp (pictures and a GIF) of an align or run folder's finger",
    )
    sh.add_argument("run_dir", help="an `mjxgrip align` or `mjxgrip run` output folder")
    sh.add_argument(
        "--pert",
        default="0,0,0",
        metavar="DX,DY,DTHETA",
        help="the part's displacement: mm, mm, deg (default 0,0,0: the nominal grasp)",
    )
    sh.add_argument("--out", default=None, help="output folder (default RUN_DIR/show)")
    _add_verbose(sh, argparse.SUPPRESS)
    sh.set_defaults(fn=cmd_show)
    cfg = sub.add_parser(
        "config", help="print the resolved task as TOML: every key with unit, range and meaning"
    )
    _add_config(cfg)
    cfg.set_defaults(fn=cmd_config)
    _add_check(sub)
    return p


def interrupted_message(command: str, args: argparse.Namespace) -> str:
    """The one line printed when Ctrl-C stops a command."""
    msg = f"mjxgrip {command}: interrupted (Ctrl-C)"
    if command == "run":
        out = getattr(args, "out", "mjxgrip_run")
        ckpt = Path(out) / "checkpoint.npz"
        if ckpt.is_file():
            msg += (
                f"; {ckpt} holds the last finished generation: continue with "
                f"`mjxgrip run ... --out {out} --resume` (same config)"
            )
        else:
            msg += "; no generation had finished, so there is no checkpoint to resume from"
    return msg


class _SigintWatch:
    """Ctrl-C (SIGINT) seen during a command: the handler raises KeyboardInterrupt as Python's
    own does, and records it. The record matters because the interrupt is not always a
    KeyboardInterrupt when it reaches `main`: raised inside a JAX host callback (the C MuJoCo
    rollouts run in one), JAX logs it and re-raises it as its own runtime error.

    With `exit_after_s`, a watchdog thread learns of the signal when it arrives (through
    `signal.set_wakeup_fd`, written by the C-level handler even while the main thread sits in
    native code: a C MuJoCo batch, an XLA call) and ends the process that many seconds later
    if the command has not stopped by then.
    """

    def __init__(self, exit_after_s: float | None = None, message=None):
        self.seen = False
        self._previous = None
        self._exit_after_s, self._message = exit_after_s, message
        self._wakeup = None

    def _handler(self, signum, frame):
        self.seen = True
        # JAX logs an exception raised in a host callback, traceback included
        logging.getLogger("jax._src.callback").setLevel(logging.CRITICAL)
        raise KeyboardInterrupt

    def _watchdog(self, sock) -> None:
        try:
            if not sock.recv(1):  # shut down: the command ended
                return
        except OSError:
            return
        time.sleep(self._exit_after_s)
        print(self._message(), file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(EXIT_INTERRUPTED)

    def __enter__(self):
        if threading.current_thread() is not threading.main_thread():
            return self
        self._previous = signal.signal(signal.SIGINT, self._handler)
        if self._exit_after_s is not None:
            import socket

            ours, theirs = socket.socketpair()
            ours.setblocking(False)
            self._wakeup = (ours, theirs, signal.set_wakeup_fd(ours.fileno()))
            threading.Thread(target=self._watchdog, args=(theirs,), daemon=True).start()
        return self

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
        if self._wakeup is not None:
            ours, theirs, previous_fd = self._wakeup
            signal.set_wakeup_fd(previous_fd)
            if not self.seen:
                theirs.shutdown(2)
                ours.close()
        return False


def _one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0] if text else ''}".rstrip(": ")


def main(argv=None, *, exit_after_interrupt_s: float | None = None) -> int:
    """The `mjxgrip` command; returns the exit status (2: bad input or an unexpected error,
    130: stopped by Ctrl-C).

    Args:
      argv: the arguments (default `sys.argv[1:]`).
      exit_after_interrupt_s: after Ctrl-C, end the process (`os._exit`) if the command has
        not stopped within this many seconds (the console script: 2 s); None = wait for it.
    """
    args = build_parser().parse_args(argv)
    # headless rendering (mjxgrip.render): EGL needs no display; set before MuJoCo is imported
    os.environ.setdefault("MUJOCO_GL", "egl")
    watch = _SigintWatch(exit_after_interrupt_s, lambda: interrupted_message(args.command, args))
    try:
        with watch:
            return args.fn(args)
    except KeyboardInterrupt:
        print(interrupted_message(args.command, args), file=sys.stderr, flush=True)
        return EXIT_INTERRUPTED
    except (InputError, FileNotFoundError, IsADirectoryError, PermissionError) as e:
        print(f"mjxgrip {args.command}: error: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # noqa: BLE001 - an unexpected error: a bug, or input not checked
        if watch.seen:  # the interrupt, wrapped on its way (see _SigintWatch)
            print(interrupted_message(args.command, args), file=sys.stderr, flush=True)
            return EXIT_INTERRUPTED
        if args.verbose:
            traceback.print_exc()
        hint = "" if args.verbose else " (rerun with -v for the traceback)"
        print(f"mjxgrip {args.command}: unexpected error: {_one_line(e)}{hint}", file=sys.stderr)
        return 2


def entry() -> None:
    """The console script: `main()`, then exit. After Ctrl-C the process exits at once
    (`os._exit`), not after the worker threads (an XLA compile, a figure, a C MuJoCo batch) have
    finished their work: every file a run writes is written atomically (a temp file renamed),
    so the last checkpoint is whole."""
    code = main(exit_after_interrupt_s=INTERRUPT_GRACE_S)
    if code == EXIT_INTERRUPTED and threading.active_count() > 1:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    entry()
