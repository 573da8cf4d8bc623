"""The `mjxgrip` command.

  mjxgrip run       [CONFIG] [--set k=v ...] [--out DIR] [--resume]   the paper's whole workflow
  mjxgrip align     [CONFIG] [--set k=v ...] [--out DIR]              finger alignment capability
  mjxgrip vision    [CONFIG] [--set k=v ...] [--out DIR]              vision error vs quantization
  mjxgrip locate    IMAGE [CONFIG] [--set k=v ...] [--out DIR]        pose of the part in a photo
                    + verdict found (exit 0) / not_found (exit 3) / ambiguous (exit 4)
  mjxgrip calibrate IMAGES... --board COLSxROWS --square-mm S [--out FILE]

CONFIG is a TOML file of overrides (or a built-in preset name: default, smoke, quick, cluster);
`--set section.key=value` overrides on top. Unknown keys are rejected.
Exit codes: 0 success (locate: part found), 2 bad input or config, 3 locate: part not found,
4 locate: ambiguous (the pose and its near-symmetric alternative score alike).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mjxgrip.config import ConfigError, load_task


def _task(args):
    return load_task(args.config, args.set or ())


def _add_common(p: argparse.ArgumentParser, out_default: str) -> None:
    p.add_argument("config", nargs="?", default=None, help="TOML overrides or a preset name")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override")
    p.add_argument("--out", default=out_default, help=f"output folder (default {out_default})")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _print_summary(title: str, data: dict, keys) -> None:
    print(f"\n{title}")
    for k in keys:
        if k in data:
            print(f"  {k}: {json.dumps(data[k])}")


def cmd_align(args) -> int:
    from mjxgrip.api import align_report

    task = _task(args)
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
    from mjxgrip.vision import vision_report

    vision_report(_task(args), Path(args.out), progress=not args.quiet)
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
    from mjxgrip.vision import locate_report

    res = locate_report(args.image, _task(args), Path(args.out))
    print(json.dumps(res, indent=2, default=str))
    return _LOCATE_EXIT[res["verdict"]]


def cmd_calibrate(args) -> int:
    from mjxgrip.vision import calibrate_cli

    try:
        cols, rows = (int(v) for v in args.board.lower().split("x"))
    except ValueError:
        raise ConfigError(
            f"--board {args.board!r} must look like COLSxROWS (inner corners)"
        ) from None
    res = calibrate_cli(
        args.images, board_cols=cols, board_rows=rows, square_mm=args.square_mm, out_path=args.out
    )
    print(json.dumps(res, indent=2, default=str))
    return 0


def cmd_run(args) -> int:
    from mjxgrip.cache import enable_compilation_cache
    from mjxgrip.parallel import initialize_distributed
    from mjxgrip.workflow import run

    task = _task(args)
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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mjxgrip", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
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
    c.set_defaults(fn=cmd_calibrate)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except (ConfigError, FileNotFoundError, IsADirectoryError, PermissionError, ValueError) as e:
        print(f"mjxgrip {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
