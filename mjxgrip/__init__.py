"""mjxgrip: design gripper fingers and tune a vision pose estimator together, in simulation.

Public API (re-exports only):
  prepare, evaluate_batch, Design, VisionParams, Metrics, check_design,
  initial_design                                                                (mjxgrip.api)
  FingerParams, PARAM_BOUNDS                                                    (mjxgrip.geometry)
  TaskSpec and the section specs, load_task                                     (mjxgrip.config)
  minimize, MinimizeResult: CMA-ES on your own objective                        (mjxgrip.optimize)
Modules: config, geometry, scene, grasp, vision, optimize, api, workflow, pipeline, schedule,
figures, align, imprint, parallel, cli.
"""

import importlib

# Lazy re-exports (PEP 562): `import mjxgrip` (and so `mjxgrip --help`) imports no JAX or
# MuJoCo; the first access of a name imports its module.
_EXPORTS = {
    **dict.fromkeys(
        (
            "Design",
            "Metrics",
            "VisionParams",
            "check_design",
            "evaluate_batch",
            "initial_design",
            "prepare",
            "task_context",
        ),
        "mjxgrip.api",
    ),
    **dict.fromkeys(
        (
            "AlignSpec",
            "ConfigError",
            "EngineSpec",
            "FingerSpec",
            "InputError",
            "OptimizeSpec",
            "PartSpec",
            "PerturbSpec",
            "SimSpec",
            "TaskSpec",
            "VisionSpec",
            "load_task",
        ),
        "mjxgrip.config",
    ),
    **dict.fromkeys(("PARAM_BOUNDS", "FingerParams"), "mjxgrip.geometry"),
    **dict.fromkeys(("minimize", "MinimizeResult"), "mjxgrip.optimize"),
}


# submodules reachable as attributes (`import mjxgrip; mjxgrip.api`), as when this file
# imported them eagerly
_SUBMODULES = (
    "align",
    "api",
    "cache",
    "cli",
    "config",
    "figures",
    "files",
    "geometry",
    "grasp",
    "imprint",
    "kernels",
    "optimize",
    "parallel",
    "pipeline",
    "scene",
    "schedule",
    "vision",
    "workflow",
)


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f"mjxgrip.{name}")
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'mjxgrip' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later accesses skip this function
    return value


def __dir__():
    return sorted([*globals(), *_EXPORTS, *_SUBMODULES])


__version__ = "0.1.0"

__all__ = [
    "AlignSpec",
    "ConfigError",
    "Design",
    "EngineSpec",
    "FingerParams",
    "FingerSpec",
    "InputError",
    "Metrics",
    "MinimizeResult",
    "OptimizeSpec",
    "PARAM_BOUNDS",
    "PartSpec",
    "PerturbSpec",
    "SimSpec",
    "TaskSpec",
    "VisionParams",
    "VisionSpec",
    "check_design",
    "evaluate_batch",
    "initial_design",
    "load_task",
    "minimize",
    "prepare",
    "task_context",
]
