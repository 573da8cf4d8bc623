"""mjxgrip: design gripper fingers and tune a vision pose estimator together, in simulation.

Public API (re-exports only):
  evaluate_batch, Design, VisionParams, Metrics, check_design, initial_design  (mjxgrip.api)
  FingerParams, PARAM_BOUNDS                                                    (mjxgrip.geometry)
  TaskSpec and the section specs, load_task                                     (mjxgrip.config)
Modules: config, geometry, scene, grasp, vision, optimize, api, workflow, imprint, parallel, cli.
"""

from mjxgrip.api import (
    Design,
    Metrics,
    VisionParams,
    check_design,
    evaluate_batch,
    initial_design,
    task_context,
)
from mjxgrip.config import (
    AlignSpec,
    ConfigError,
    EngineSpec,
    FingerSpec,
    OptimizeSpec,
    PartSpec,
    PerturbSpec,
    SimSpec,
    TaskSpec,
    VisionSpec,
    load_task,
)
from mjxgrip.geometry import PARAM_BOUNDS, FingerParams

__version__ = "0.1.0"

__all__ = [
    "AlignSpec",
    "ConfigError",
    "Design",
    "EngineSpec",
    "FingerParams",
    "FingerSpec",
    "Metrics",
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
    "task_context",
]
