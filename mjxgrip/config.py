"""Task specification: frozen, hashable spec dataclasses and TOML loading with dotted overrides.

A task is a tree of frozen dataclasses (`TaskSpec` at the root). Every field has a default, so the
built-in default task is `TaskSpec()`; a TOML config file holds *overrides only*, and `--set
section.key=value` overrides on top of it. Unknown sections or keys are rejected with the list of
allowed ones. Specs are hashable, so a `TaskSpec` is a valid `static_argnames` value: one compile
per task.

Units: config keys carry their unit in the name (`_mm`, `_deg`, `_s`, `_n`, `_kg_m3`); the library
converts to SI (metres, radians, seconds, newtons) at the boundary.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = [
    "ConfigError",
    "InputError",
    "PartSpec",
    "FingerSpec",
    "SimSpec",
    "PerturbSpec",
    "AlignSpec",
    "EngineSpec",
    "VisionSpec",
    "OptimizeSpec",
    "ParallelSpec",
    "TaskSpec",
    "load_task",
    "apply_overrides",
    "task_to_dict",
    "builtin_config",
]


# The finger's parameters (mjxgrip.geometry.FingerParams fields), in order.
FINGER_FIELDS = (
    "length",
    "width",
    "depth",
    "chfdepth",
    "chfangle",
    "cutdepth",
    "cutangle",
    "cutfill",
    "cutwidth",
    "wallangle1",
    "wallangle2",
    "tcpoffset",
    "jawdist",
    "stroke",
    "force",
)


class InputError(ValueError):
    """Bad input from the user (a config, a file, a command-line option): the message names it
    and says what is wrong. The command line prints it as one line, without a traceback."""


class ConfigError(InputError):
    """A config file, override or spec value is invalid; the message names the field."""


# Seeds are PRNG seeds of `jax.random.key` (and NumPy): non-negative 32-bit integers.
MAX_SEED = 2**32 - 1
# Size limits, checked before any work: the perturbation grid (nx * ny * nt grasps, about 1 kB
# of host and device buffers per grasp through the rollouts) and the rollouts of one CMA-ES
# generation (population x (grid + align.num_compensation_grasps)). The default task has 495
# grid grasps and 32 x 1024 rollouts per generation; a 1001^3 grid would need terabytes.
MAX_GRID_GRASPS = 1_000_000
MAX_GENERATION_ROLLOUTS = 1 << 26


def _check_range(section: str, name: str, value: float, lo: float, hi: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and lo <= value <= hi):
        raise ConfigError(f"{section}.{name} = {value!r} is out of range: allowed [{lo}, {hi}]")


def _check_choice(section: str, name: str, value: str, allowed: Sequence[str]) -> None:
    if value not in allowed:
        raise ConfigError(
            f"{section}.{name} = {value!r} is not allowed: choose one of {list(allowed)}"
        )


@dataclasses.dataclass(frozen=True)
class PartSpec:
    """The part to grasp. `kind="default"` is the built-in lever; `kind="mesh"` loads `path`."""

    kind: str = "default"
    path: str = ""
    units: str = "mm"  # units of the mesh file: "m", "mm" or "in"
    density_kg_m3: float = 7850.0  # steel
    max_hulls: int = 8  # convex decomposition bound for a user mesh
    max_hull_vertices: int = 48  # per hull; MJX convex collision cost grows with it
    # Rotational symmetry about the vertical through the centre of mass in the resting pose:
    # "none", "axial" (every turn maps the part onto itself: the in-hand yaw is not checked) or
    # "n-fold" (`symmetry_order` N >= 2 turns of 360/N deg: the yaw is checked modulo 360/N deg).
    # align.tol_theta_deg checks the tilt in every case. `mjxgrip align` detects the mesh's
    # symmetry (geometry.detect_symmetry) and warns when it differs from this key.
    symmetry: str = "none"
    symmetry_order: int = 1
    # a mesh of several disjoint solids is refused unless this takes them as one rigid body
    allow_multiple_bodies: bool = False

    def __post_init__(self):
        _check_choice("part", "kind", self.kind, ("default", "mesh"))
        _check_choice("part", "units", self.units, ("m", "mm", "in"))
        _check_choice("part", "symmetry", self.symmetry, ("none", "axial", "n-fold"))
        _check_range("part", "symmetry_order", self.symmetry_order, 1, 360)
        if self.symmetry == "n-fold" and self.symmetry_order < 2:
            raise ConfigError(
                f"part.symmetry_order = {self.symmetry_order!r} is out of range for part.symmetry "
                "= 'n-fold': allowed [2, 360]"
            )
        if self.symmetry != "n-fold" and self.symmetry_order != 1:
            raise ConfigError(
                f"part.symmetry_order = {self.symmetry_order!r} is only used with part.symmetry "
                f"= 'n-fold' (got part.symmetry = {self.symmetry!r}); leave it at 1"
            )
        _check_range("part", "density_kg_m3", self.density_kg_m3, 100.0, 25000.0)
        _check_range("part", "max_hulls", self.max_hulls, 1, 64)
        _check_range("part", "max_hull_vertices", self.max_hull_vertices, 8, 256)
        if self.kind == "mesh" and not self.path:
            raise ConfigError(
                "part.path is empty: part.kind = 'mesh' needs the path of an STL/OBJ file"
            )


@dataclasses.dataclass(frozen=True)
class FingerSpec:
    """Static finger topology and the initial (nominal) finger parameters.

    `cut` picks the cut-out family; the parameters of all families are always present so that
    the geometry has one fixed set of boxes. Lengths in mm, angles in degrees, force in newtons.
    See `mjxgrip.geometry.FingerParams` for meanings and bounds.
    """

    cut: str = "v"  # "flat", "v", "flat_v" (cutfill), "trapezoid" (cutwidth + two wall angles)
    length_mm: float = 40.0
    width_mm: float = 12.0
    depth_mm: float = 20.0
    chfdepth: float = 0.2
    chfangle_deg: float = 45.0
    cutdepth_mm: float = 4.5
    cutangle_deg: float = 90.0
    cutfill: float = 0.0
    cutwidth_mm: float = 2.0
    wallangle1_deg: float = 45.0
    wallangle2_deg: float = 45.0
    tcpoffset_mm: float = 4.0
    jawdist_mm: float = 0.0
    stroke_mm: float = 50.0
    force_n: float = 20.0
    # kind = "imprint": the cut-out is the part's imprint in the blank length x width x depth
    # (mjxgrip.imprint; `cut` and the cut-out parameters above are then unused). The part's end
    # sits press_depth_mm deep at the seat; the imprint is grown by clearance_mm and swept over
    # +-sweep_theta_deg (num_sweep_theta samples) withdrawn up to sweep_z_mm along the closing
    # axis (num_sweep_z levels) for a lead-in; bounded by max_pieces convex pieces of at most
    # max_piece_vertices vertices. Defaults: the best of 18 settings on a 189-grasp grid of the
    # default lever (press 3.5 mm, 0.1 mm clearance, +-10 deg over a 2 mm lead-in; see
    # docs/IMPRINT.md): deeper presses and the lead-in widen the capture range.
    kind: str = "param"  # "param" (the parametrized cut-out) or "imprint"
    press_depth_mm: float = 3.5
    clearance_mm: float = 0.1
    sweep_theta_deg: float = 10.0
    num_sweep_theta: int = 5
    sweep_z_mm: float = 2.0
    num_sweep_z: int = 3
    max_pieces: int = 24
    max_piece_vertices: int = 32

    def __post_init__(self):
        _check_choice("finger", "cut", self.cut, ("flat", "v", "flat_v", "trapezoid"))
        _check_choice("finger", "kind", self.kind, ("param", "imprint"))
        force = self.force_n
        if not (isinstance(force, int | float) and math.isfinite(force) and 0 < force <= 200):
            raise ConfigError(
                f"finger.force_n = {force!r} is out of range: allowed (0, 200] N (the jaws are "
                "force motors: without a grip force they never close on the part)"
            )
        if not (isinstance(self.press_depth_mm, int | float) and self.press_depth_mm > 0):
            raise ConfigError(
                f"finger.press_depth_mm = {self.press_depth_mm!r} is out of range: allowed (0, 50]"
            )
        _check_range("finger", "press_depth_mm", self.press_depth_mm, 0.0, 50.0)
        _check_range("finger", "clearance_mm", self.clearance_mm, 0.0, 5.0)
        _check_range("finger", "sweep_theta_deg", self.sweep_theta_deg, 0.0, 90.0)
        _check_range("finger", "num_sweep_theta", self.num_sweep_theta, 1, 65)
        _check_range("finger", "sweep_z_mm", self.sweep_z_mm, 0.0, 50.0)
        _check_range("finger", "num_sweep_z", self.num_sweep_z, 1, 32)
        _check_range("finger", "max_pieces", self.max_pieces, 1, 64)
        _check_range("finger", "max_piece_vertices", self.max_piece_vertices, 8, 256)


# The jaw servo's gains, the same for every design (mjxgrip/scene.py): a position loop critically
# damped with the finger's mass; its damping is explicit, stable while kv dt / m < 2.
JAW_SERVO_KP_N_M = 20000.0
JAW_SERVO_KV_N_S_M = 63.0


@dataclasses.dataclass(frozen=True)
class SimSpec:
    """Physics and the grasp schedule (approach -> close -> lift -> hold).

    Contact model (docs/physics.md): rigid-body Coulomb friction is what real fingers obey, and
    MuJoCo's soft contacts creep under any tangential load. Measured on closed forms (lateral
    capture of a round boss by V-grooves, a part on a tilted plane, the wedge's holding force):
    the elliptic cone at impratio 100 removes the creep (a held lever drifts < 1 um over the
    hold; at impratio 1 its capture followed the frictionless groove mouth at any friction), and
    a 1 ms step with a 2 ms contact time constant keeps the contact stiff enough (0.3 mm
    penetration at 80 N on the 20 g lever) that outcomes depend neither on force nor on part
    mass. Newton stops at its tolerance (at most 9-16 iterations were used); the caps only bound
    the hardest steps.
    """

    timestep_s: float = 0.001
    iterations: int = 50
    ls_iterations: int = 20
    cone: str = "elliptic"
    impratio: float = 100.0
    # finger <-> part sliding friction (the finger's geoms set it alone: per-pair priority);
    # printed plastic (PLA, PETG) on steel, dry: 0.3-0.45. A V-groove of half-angle alpha centres
    # only while friction < cot(alpha), and its capture shrinks as friction grows.
    friction_finger: float = 0.4
    friction_table: float = 0.3  # part <-> table sliding friction
    # Schedule. Each rollout starts with the jaws 1 mm clear of the displaced part (their free
    # travel is not simulated) and the hand at its grasp height (approach_s = 0: a descent of
    # fingers that clear the part touches nothing); a part the open jaws do not clear is an
    # approach collision. The close covers 1 mm + seating in a groove at 50 mm/s and the force's
    # rise to its clamp (1000 N/s). A 10 mm lift clears the table; its cosine ramp peaks at
    # (pi / lift_s)^2 lift_mm / 2 = 2.2 m/s^2. The hold's last half is the settled window.
    approach_s: float = 0.0
    close_s: float = 0.15
    lift_s: float = 0.15
    hold_s: float = 0.1
    lift_mm: float = 10.0
    # jaw servo closing speed, the same for every force. Slow enough to be quasi-static: at 100
    # mm/s the impact decided grasps near the capture boundary, so a 2 g and a 20 g lever agreed
    # on 92 % of a grid's aligned flags (97 % at 50 mm/s, 99 % at 30 mm/s)
    close_speed_mm_s: float = 50.0
    hand_mass_kg: float = 0.3  # the lifted hand (gravity-compensated by the lift servo)
    finger_mass_kg: float = 0.05  # each finger body (its geoms carry no mass)
    # contact time constant (damping ratio 1); >= 2 time steps for a stable integration
    contact_timeconst_s: float = 0.002
    # contact impedance: 0.95 at first touch, contact_dmax at contact_width_mm penetration
    contact_dmax: float = 0.99
    contact_width_mm: float = 1.0
    tip_clearance_mm: float = 1.0  # finger tip height above the table while grasping

    def __post_init__(self):
        # the jaw servo's explicit damping is stable up to 1.5 ms (JAW_SERVO_KV_N_S_M)
        _check_range("sim", "timestep_s", self.timestep_s, 1e-4, 0.0015)
        _check_range("sim", "iterations", self.iterations, 1, 100)
        _check_range("sim", "ls_iterations", self.ls_iterations, 1, 50)
        _check_choice("sim", "cone", self.cone, ("elliptic", "pyramidal"))
        _check_range("sim", "impratio", self.impratio, 1.0, 1000.0)
        _check_range("sim", "friction_finger", self.friction_finger, 0.0, 3.0)
        _check_range("sim", "friction_table", self.friction_table, 0.0, 3.0)
        for name in ("approach_s", "close_s", "lift_s", "hold_s"):
            _check_range("sim", name, getattr(self, name), 0.0, 10.0)
        _check_range("sim", "lift_mm", self.lift_mm, 1.0, 500.0)
        _check_range("sim", "close_speed_mm_s", self.close_speed_mm_s, 1.0, 2000.0)
        _check_range("sim", "hand_mass_kg", self.hand_mass_kg, 1e-3, 100.0)
        _check_range("sim", "finger_mass_kg", self.finger_mass_kg, 1e-4, 10.0)
        _check_range(
            "sim", "contact_timeconst_s", self.contact_timeconst_s, 2 * self.timestep_s, 1.0
        )
        _check_range("sim", "tip_clearance_mm", self.tip_clearance_mm, 0.0, 50.0)
        lightest = 1.1 * JAW_SERVO_KV_N_S_M * self.timestep_s / 2.0
        if self.finger_mass_kg < lightest:
            raise ConfigError(
                f"sim.finger_mass_kg = {self.finger_mass_kg!r} is out of range for sim.timestep_s"
                f" = {self.timestep_s!r}: the jaw servo (damping {JAW_SERVO_KV_N_S_M} N s/m) is "
                f"stable only from {lightest:.4g} kg; allowed [{lightest:.4g}, 10.0]"
            )
        _check_range("sim", "contact_dmax", self.contact_dmax, 0.95, 0.9999)
        _check_range("sim", "contact_width_mm", self.contact_width_mm, 1e-3, 10.0)


@dataclasses.dataclass(frozen=True)
class PerturbSpec:
    """Perturbations of the part's planar pose relative to the nominal grasp.

    `mode="grid"`: a regular grid, `(min, max, steps)` per axis. `mode="uniform"`: `num_samples`
    draws uniform in +-`sigma_*` per axis.
    """

    mode: str = "grid"
    x_mm: tuple[float, float, int] = (-4.0, 4.0, 5)  # along the closing axis
    y_mm: tuple[float, float, int] = (-4.0, 4.0, 9)  # lateral
    theta_deg: tuple[float, float, int] = (-15.0, 15.0, 11)
    sigma_x_mm: float = 3.0
    sigma_y_mm: float = 3.0
    sigma_theta_deg: float = 8.0
    num_samples: int = 512
    seed: int = 0  # PRNG seed of the uniform draws

    def __post_init__(self):
        _check_choice("perturb", "mode", self.mode, ("grid", "uniform"))
        for name in ("x_mm", "y_mm", "theta_deg"):
            axis = getattr(self, name)
            if len(axis) != 3:
                raise ConfigError(f"perturb.{name} = {axis!r} must be [min, max, steps]")
            lo, hi, steps = axis
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise ConfigError(f"perturb.{name} = {axis!r}: need finite min <= max")
            _check_range("perturb", f"{name}[steps]", steps, 1, 1001)
        _check_range("perturb", "sigma_x_mm", self.sigma_x_mm, 0.0, 50.0)
        _check_range("perturb", "sigma_y_mm", self.sigma_y_mm, 0.0, 50.0)
        _check_range("perturb", "sigma_theta_deg", self.sigma_theta_deg, 0.0, 90.0)
        _check_range("perturb", "num_samples", self.num_samples, 1, 10_000_000)
        _check_range("perturb", "seed", self.seed, 0, MAX_SEED)
        num = self.x_mm[2] * self.y_mm[2] * self.theta_deg[2]
        if num > MAX_GRID_GRASPS:
            raise ConfigError(
                f"perturb.x_mm, y_mm, theta_deg: the grid has {self.x_mm[2]} x {self.y_mm[2]} x "
                f"{self.theta_deg[2]} = {num} grasps, more than the limit of {MAX_GRID_GRASPS}: "
                "use fewer steps"
            )


@dataclasses.dataclass(frozen=True)
class AlignSpec:
    """Tolerances of the final in-hand pose against the expected (nominal) one, per degree of
    freedom; the same tolerances bound how far the part may move in the hand over the lift and
    hold before the grasp counts as slipped."""

    tol_x_mm: float = 0.5
    tol_y_mm: float = 0.5
    tol_z_mm: float = 0.5  # height in the hand (slip along the fingers)
    tol_theta_deg: float = 1.0  # yaw (modulo the part's symmetry)
    tol_tilt_deg: float = 1.0  # tilt of the part's vertical axis
    target_rate: float = 0.99  # "can compensate" threshold on the compensation rate
    # evaluate_batch: grasps drawn from each design's vision error distribution (the grid adds
    # its own: 5 x 9 x 11 = 495 by default, so 529 more make 1024 grasps per design)
    num_compensation_grasps: int = 529
    num_vision_scenes: int = 1000  # scenes of the vision table the errors are drawn from
    stress_limit_mpa: float = 25.0  # finger material limit for the stress index (printed plastic)
    # Vision runtime model runtime(N) = intercept + per_template * N seconds per image; with
    # per_template = 0 it is measured on the current device when the task is first evaluated.
    runtime_intercept_s: float = 0.0
    runtime_per_template_s: float = 0.0

    def __post_init__(self):
        for name in ("tol_x_mm", "tol_y_mm", "tol_z_mm", "tol_theta_deg", "tol_tilt_deg"):
            _check_range("align", name, getattr(self, name), 1e-6, 100.0)
        _check_range("align", "target_rate", self.target_rate, 0.0, 1.0)
        _check_range("align", "num_compensation_grasps", self.num_compensation_grasps, 1, 10**7)
        _check_range("align", "num_vision_scenes", self.num_vision_scenes, 1, 10**6)
        _check_range("align", "stress_limit_mpa", self.stress_limit_mpa, 1e-3, 1e5)
        _check_range("align", "runtime_intercept_s", self.runtime_intercept_s, 0.0, 1e3)
        _check_range("align", "runtime_per_template_s", self.runtime_per_template_s, 0.0, 1e3)


@dataclasses.dataclass(frozen=True)
class EngineSpec:
    """Which physics engine runs the rollouts."""

    engine: str = "auto"  # "auto": MJX on GPU, C MuJoCo (mujoco.rollout) otherwise
    # MJX implementation: "warp" (MuJoCo Warp; `pip install mjxgrip[warp]`; CUDA GPUs, or the CPU
    # for tests), "jax", or
    # "auto": Warp on a GPU where warp-lang is installed, JAX otherwise
    impl: str = "auto"
    num_threads: int = 0  # C engine threads; 0 = all cores
    # MJX worlds (designs x grasps) per rollout call; a larger batch runs in sequential chunks
    # of whole designs inside the same compiled evaluation, which also bounds the GPU memory
    # (its buffers scale with the worlds of one call). 0 = no limit, all designs in one call.
    # 16384: MuJoCo Warp's fastest batch of the default scene on an H100 (rollouts/s at 4096,
    # 8192, 16384, 32768, 65536 worlds: 5328, 6622, 6884, 5120, 4020; benchmarks/RESULTS.md),
    # so the default task's 32 x 1024 worlds run as two calls of 16 designs.
    max_worlds: int = 16384

    def __post_init__(self):
        _check_choice("engine", "engine", self.engine, ("auto", "mjx", "c"))
        _check_choice("engine", "impl", self.impl, ("auto", "jax", "warp"))
        _check_range("engine", "num_threads", self.num_threads, 0, 4096)
        _check_range("engine", "max_worlds", self.max_worlds, 0, 1 << 24)


@dataclasses.dataclass(frozen=True)
class VisionSpec:
    """Camera, synthetic scenes, templates, matcher and error model (owned by mjxgrip.vision).

    Camera: pinhole, no distortion; `fx_px`..`cy_px` are OpenCV intrinsics (pixel centres at
    integer coordinates). Its centre sits at (`camera_x_mm`, `camera_y_mm`, `camera_height_mm`)
    in the table frame; with zero tilts and yaw it looks straight down with image columns along
    table +x and image rows along table -y. Tilts rotate it about table x then y, yaw about z.
    The light is a point at the camera centre plus the `light_*_mm` offset ("behind the camera").
    Scene poses: x, y uniform in +-`pose_x_mm`, +-`pose_y_mm`; theta uniform over
    [-theta_range_deg / 2, theta_range_deg / 2) (360 = all orientations, periodic).
    Intensities are in image units [0, 1].
    """

    theta_step_deg: float = 5.0
    # camera
    image_width_px: int = 640
    image_height_px: int = 480
    fx_px: float = 1000.0
    fy_px: float = 1000.0
    cx_px: float = 319.5
    cy_px: float = 239.5
    camera_x_mm: float = 0.0
    camera_y_mm: float = 0.0
    camera_height_mm: float = 300.0
    camera_tilt_x_deg: float = 0.0
    camera_tilt_y_deg: float = 0.0
    camera_yaw_deg: float = 0.0
    # scene
    light_x_mm: float = -100.0  # light position relative to the camera centre
    light_y_mm: float = -60.0
    light_z_mm: float = 150.0
    part_intensity: float = 0.8
    shadow_strength: float = 0.5  # fraction of the background light the shadow removes
    background: str = "fractal"  # "fractal" (new seeded texture per scene), "flat", "image"
    background_path: str = ""  # grayscale image for background = "image" (resized to fit)
    background_mean: float = 0.4
    background_contrast: float = 0.12  # std of the fractal texture
    texture_beta: float = 1.5  # power spectrum ~ 1 / f^beta between the two wavelengths
    texture_min_wavelength_px: float = 3.0
    texture_max_wavelength_px: float = 120.0
    blur_sigma_px: float = 0.7  # Gaussian point spread of the optics
    noise_std: float = 0.02  # pixel Gaussian noise
    gain_std: float = 0.05  # per-scene Gaussian gain (multiplier 1 + N(0, gain_std))
    offset_std: float = 0.03  # per-scene Gaussian offset
    pose_x_mm: float = 10.0
    pose_y_mm: float = 10.0
    theta_range_deg: float = 360.0
    # templates and matcher
    mask: str = "disc"  # "disc" (one shared circular mask), "band" (silhouette + margin), "full"
    template_margin_px: int = 3
    search_margin_px: int = 2  # extra search window around the semi-known range
    pyramid_levels: int = 2  # 0 = exhaustive full-resolution search only
    num_candidates: int = 3  # angle peaks kept at the coarse level
    fine_window_deg: float = 3.0  # fine level evaluates +-this around each coarse candidate
    refine_steps: int = 0  # optax (Adam) continuous refinement steps after the parabola; 0 = off
    refine_lr_px: float = 0.1  # Adam step, in pixels of motion at the part's rim
    batch_size: int = 16  # images per matcher chunk (bounds memory)
    # `locate` verification and verdict (mjxgrip.vision.verdict): the matcher's pose and its
    # near-symmetric alternatives (theta + each of `symmetry_deg`) are re-scored at full
    # resolution (high-passed) with templates every min(verify_step_deg, theta_step_deg) within
    # +-theta_step_deg / 2 of each; the better one is reported. The verdict compares its score
    # with the best scores on `verdict_num_images` part-free images of the camera and background
    # model (threshold at the false-alarm probability `verdict_false_alarm` of a Gumbel fit), and
    # its margin over the alternative with `verdict_margin_fraction` x the 1 % quantile of the
    # margins on rendered parts.
    verify_step_deg: float = 1.0  # 0 = report the matcher's pose unverified
    symmetry_deg: tuple[float, ...] = (180.0,)  # () = no symmetric alternative
    verdict_num_images: int = 64
    verdict_false_alarm: float = 1e-3
    verdict_margin_fraction: float = 0.25
    # error model
    num_scenes: int = 1000
    error_steps_deg: tuple[float, ...] = (0.5, 1.0, 2.0, 3.0, 5.0, 10.0, 15.0, 20.0)
    gross_angle_deg: float = 10.0  # |angle error| above max(this, step) is a gross failure
    gross_position_mm: float = 2.0
    table_step_deg: float = 0.5  # fine angle grid of the optimizer's VisionTable
    runtime_images: int = 8  # images timed per quantization (OpenCV and JAX)
    # The matcher whose per-pick runtime the optimizer trades against (unless align.runtime_*
    # give the coefficients): "opencv" times OpenCV one image at a time on one CPU core, as a
    # vision PC runs each pick, the same on any machine that runs mjxgrip; "jax" times the JAX
    # matcher batched on the current device (throughput; on a GPU nearly flat in the template
    # count, which leaves the optimizer no runtime to trade).
    runtime_backend: str = "opencv"
    seed: int = 0

    def __post_init__(self):
        r = _check_range
        r("vision", "theta_step_deg", self.theta_step_deg, 0.05, 90.0)
        r("vision", "image_width_px", self.image_width_px, 16, 8192)
        r("vision", "image_height_px", self.image_height_px, 16, 8192)
        r("vision", "fx_px", self.fx_px, 1.0, 1e6)
        r("vision", "fy_px", self.fy_px, 1.0, 1e6)
        r("vision", "cx_px", self.cx_px, 0.0, float(self.image_width_px))
        r("vision", "cy_px", self.cy_px, 0.0, float(self.image_height_px))
        r("vision", "camera_x_mm", self.camera_x_mm, -1e5, 1e5)
        r("vision", "camera_y_mm", self.camera_y_mm, -1e5, 1e5)
        r("vision", "camera_height_mm", self.camera_height_mm, 1.0, 1e5)
        r("vision", "camera_tilt_x_deg", self.camera_tilt_x_deg, -80.0, 80.0)
        r("vision", "camera_tilt_y_deg", self.camera_tilt_y_deg, -80.0, 80.0)
        r("vision", "camera_yaw_deg", self.camera_yaw_deg, -180.0, 180.0)
        for name in ("light_x_mm", "light_y_mm", "light_z_mm"):
            r("vision", name, getattr(self, name), -1e5, 1e5)
        r("vision", "part_intensity", self.part_intensity, 0.0, 1.0)
        r("vision", "shadow_strength", self.shadow_strength, 0.0, 1.0)
        _check_choice("vision", "background", self.background, ("fractal", "flat", "image"))
        if self.background == "image" and not self.background_path:
            raise ConfigError("vision.background_path is empty: background = 'image' needs a file")
        r("vision", "background_mean", self.background_mean, 0.0, 1.0)
        r("vision", "background_contrast", self.background_contrast, 0.0, 0.5)
        r("vision", "texture_beta", self.texture_beta, 0.0, 4.0)
        r("vision", "texture_min_wavelength_px", self.texture_min_wavelength_px, 2.0, 1e4)
        r(
            "vision",
            "texture_max_wavelength_px",
            self.texture_max_wavelength_px,
            self.texture_min_wavelength_px,
            1e5,
        )
        r("vision", "blur_sigma_px", self.blur_sigma_px, 0.0, 10.0)
        r("vision", "noise_std", self.noise_std, 0.0, 0.5)
        r("vision", "gain_std", self.gain_std, 0.0, 0.5)
        r("vision", "offset_std", self.offset_std, 0.0, 0.5)
        r("vision", "pose_x_mm", self.pose_x_mm, 0.0, 1000.0)
        r("vision", "pose_y_mm", self.pose_y_mm, 0.0, 1000.0)
        r("vision", "theta_range_deg", self.theta_range_deg, 0.0, 360.0)
        _check_choice("vision", "mask", self.mask, ("disc", "band", "full"))
        r("vision", "template_margin_px", self.template_margin_px, 0, 100)
        r("vision", "search_margin_px", self.search_margin_px, 0, 1000)
        r("vision", "pyramid_levels", self.pyramid_levels, 0, 4)
        r("vision", "num_candidates", self.num_candidates, 1, 32)
        r("vision", "fine_window_deg", self.fine_window_deg, 0.0, 90.0)
        r("vision", "refine_steps", self.refine_steps, 0, 10_000)
        r("vision", "refine_lr_px", self.refine_lr_px, 1e-6, 10.0)
        r("vision", "batch_size", self.batch_size, 1, 4096)
        if self.verify_step_deg != 0.0:
            r("vision", "verify_step_deg", self.verify_step_deg, 0.05, 90.0)
        for i, a in enumerate(self.symmetry_deg):
            r("vision", f"symmetry_deg[{i}]", a, 1.0, 359.0)
        r("vision", "verdict_num_images", self.verdict_num_images, 8, 100_000)
        r("vision", "verdict_false_alarm", self.verdict_false_alarm, 1e-9, 0.5)
        r("vision", "verdict_margin_fraction", self.verdict_margin_fraction, 0.0, 1.0)
        r("vision", "num_scenes", self.num_scenes, 1, 10_000_000)
        if not self.error_steps_deg:
            raise ConfigError("vision.error_steps_deg is empty: give at least one step in degrees")
        for i, step in enumerate(self.error_steps_deg):
            r("vision", f"error_steps_deg[{i}]", step, 0.05, 90.0)
        r("vision", "gross_angle_deg", self.gross_angle_deg, 0.0, 180.0)
        r("vision", "gross_position_mm", self.gross_position_mm, 0.0, 1000.0)
        r("vision", "table_step_deg", self.table_step_deg, 0.05, 5.0)
        r("vision", "runtime_images", self.runtime_images, 1, 100_000)
        _check_choice("vision", "runtime_backend", self.runtime_backend, ("opencv", "jax"))


@dataclasses.dataclass(frozen=True)
class OptimizeSpec:
    """Joint CMA-ES optimization (owned by mjxgrip.optimize).

    The search runs over normalized parameters in [0, 1]^n. `population = 0` picks the CMA-ES
    default 4 + floor(3 ln n). `bounds = "transform"` maps the unbounded CMA-ES samples into the box
    through pycma's periodic linear-quadratic transform (identity on [0.05, 0.95]); `"none"` hands
    the raw samples to the objective (unbounded problems, optimizer validation). The joint objective
    (`mjxgrip.optimize.joint_objective`) is runtime_s / runtime_ref_s + penalty_weight * (shortfall
    of the compensation rate + overstress + insanity) - margin_weight * surplus compensation.
    """

    num_generations: int = 30
    population: int = 32
    seed: int = 0  # PRNG seed of the CMA-ES samples and the vision-error draws
    sigma_init: float = 0.25  # initial CMA-ES step size, in normalized [0, 1] units
    bounds: str = "transform"
    runtime_ref_s: float = 0.1  # vision runtime that counts as 1.0 in the joint objective
    penalty_weight: float = 1e4  # per unit of constraint violation (rate shortfall etc.)
    margin_weight: float = 0.1  # tie-break reward per unit of compensation rate above target
    checkpoint_every: int = 1  # generations between checkpoints; 0 = no checkpoints
    # `mjxgrip run` picks its final design on this many fresh vision-error draws, not by the
    # optimizer's best-so-far (the luckiest of many noisy draws); 0 = keep the best-so-far
    reselect_draws: int = 3
    # ... among the run's best `reselect_candidates` distinct candidates by fitness, the initial
    # design included (at most the population). 16: in five H100 runs of the default task
    # (2026-12-22) the choice among 32 was the optimizer's 2nd or 3rd best, and a candidate's
    # pooled rate comes from its own rollouts alone, so 16 would have chosen the same design in
    # each, for half the re-selection's rollouts
    reselect_candidates: int = 16
    # what `mjxgrip run` optimizes: these finger parameters (within geometry.PARAM_BOUNDS) and
    # the vision rotation step in [vision.table_step_deg, max_theta_step_deg]
    finger_params: tuple[str, ...] = ("cutdepth", "cutangle", "depth", "width", "force")
    # the search range of each `finger_params` entry in its FingerSpec unit (mm, deg, N), e.g.
    # your gripper's force range: one [lo, hi] per entry, in order, inside geometry.PARAM_BOUNDS
    # and around the task's finger; empty = PARAM_BOUNDS for all
    finger_ranges: tuple[tuple[float, float], ...] = ()
    max_theta_step_deg: float = 20.0

    def __post_init__(self):
        _check_range("optimize", "num_generations", self.num_generations, 1, 100_000)
        _check_range("optimize", "population", self.population, 0, 100_000)
        if self.population == 1:
            raise ConfigError(
                "optimize.population = 1 is out of range: allowed 0 (auto) or [2, 100000]"
            )
        _check_range("optimize", "seed", self.seed, 0, 2**32 - 1)
        _check_range("optimize", "sigma_init", self.sigma_init, 1e-6, 1.0)
        _check_choice("optimize", "bounds", self.bounds, ("transform", "none"))
        _check_range("optimize", "runtime_ref_s", self.runtime_ref_s, 1e-9, 1e6)
        _check_range("optimize", "penalty_weight", self.penalty_weight, 0.0, 1e12)
        _check_range("optimize", "margin_weight", self.margin_weight, 0.0, 1e6)
        _check_range("optimize", "checkpoint_every", self.checkpoint_every, 0, 100_000)
        _check_range("optimize", "reselect_draws", self.reselect_draws, 0, 1000)
        _check_range("optimize", "reselect_candidates", self.reselect_candidates, 2, 100_000)
        _check_range("optimize", "max_theta_step_deg", self.max_theta_step_deg, 0.1, 90.0)
        for name in self.finger_params:
            _check_choice("optimize", "finger_params[]", name, FINGER_FIELDS)
        if len(set(self.finger_params)) != len(self.finger_params):
            raise ConfigError(f"optimize.finger_params = {list(self.finger_params)} has duplicates")
        if self.finger_ranges and len(self.finger_ranges) != len(self.finger_params):
            raise ConfigError(
                f"optimize.finger_ranges has {len(self.finger_ranges)} entries: give one [lo, hi] "
                f"per optimize.finger_params entry {list(self.finger_params)}, or none"
            )
        for i, (lo, hi) in enumerate(self.finger_ranges):
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ConfigError(
                    f"optimize.finger_ranges[{i}] = [{lo}, {hi}] (for {self.finger_params[i]}) "
                    "must be finite with lo < hi"
                )


@dataclasses.dataclass(frozen=True)
class ParallelSpec:
    """Devices and processes (owned by mjxgrip.parallel).

    `devices`: "auto" = every device of every process; "single" = this process's first device
    (no sharding); or a count "N" (N devices; over several processes N must be a multiple of the
    process count, taking N / num_processes devices from each). A TOML integer is not accepted
    here: write `devices = "2"`.
    Processes: `coordinator_address` ("host:port" of process 0), `num_processes` and `process_id`
    are detected when left at "", 0 and -1 (JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES /
    JAX_PROCESS_ID, then SLURM, then Open MPI; none found = one process). -1, not 0, means
    "detect" for `process_id` because 0 is a valid id.
    """

    devices: str = "auto"
    coordinator_address: str = ""
    num_processes: int = 0
    process_id: int = -1
    timeout_s: int = 300  # how long processes wait for each other at initialization

    def __post_init__(self):
        devices = self.devices
        if isinstance(devices, int) and not isinstance(devices, bool):
            object.__setattr__(self, "devices", devices := str(devices))
        if not (
            isinstance(devices, str)
            and (devices in ("auto", "single") or (devices.isdigit() and int(devices) >= 1))
        ):
            raise ConfigError(
                f"parallel.devices = {devices!r} is not allowed: choose 'auto', 'single' or a "
                "device count >= 1 (as a string, e.g. '2')"
            )
        addr = self.coordinator_address
        if addr:
            host, _, port = addr.rpartition(":")
            if not (host and port.isdigit() and 1 <= int(port) <= 65535):
                raise ConfigError(
                    f"parallel.coordinator_address = {addr!r} must be 'host:port' with a port in "
                    "[1, 65535], or '' to detect it"
                )
        _check_range("parallel", "num_processes", self.num_processes, 0, 100_000)
        hi = self.num_processes - 1 if self.num_processes else 99_999
        _check_range("parallel", "process_id", self.process_id, -1, hi)
        _check_range("parallel", "timeout_s", self.timeout_s, 1, 86_400)


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """The whole task. `TaskSpec()` is the built-in default task."""

    part: PartSpec = PartSpec()
    finger: FingerSpec = FingerSpec()
    sim: SimSpec = SimSpec()
    perturb: PerturbSpec = PerturbSpec()
    align: AlignSpec = AlignSpec()
    engine: EngineSpec = EngineSpec()
    vision: VisionSpec = VisionSpec()
    optimize: OptimizeSpec = OptimizeSpec()
    parallel: ParallelSpec = ParallelSpec()

    def __post_init__(self):
        # cross-section checks (and the vision seed: VisionSpec is owned by mjxgrip.vision)
        _check_range("vision", "seed", self.vision.seed, 0, MAX_SEED)
        p = self.perturb
        grid = p.x_mm[2] * p.y_mm[2] * p.theta_deg[2]
        per_design = grid + self.align.num_compensation_grasps
        pop = self.optimize.population
        if pop == 0:  # CMA-ES default for the optimized finger parameters + the rotation step
            pop = 4 + int(3 * math.log(len(self.optimize.finger_params) + 1))
        if pop * per_design > MAX_GENERATION_ROLLOUTS:
            raise ConfigError(
                f"optimize.population x (perturb grid + align.num_compensation_grasps) = {pop} x "
                f"({grid} + {self.align.num_compensation_grasps}) = {pop * per_design} rollouts "
                f"per generation, more than the limit of {MAX_GENERATION_ROLLOUTS}: lower "
                "optimize.population, align.num_compensation_grasps or the steps of perturb.x_mm, "
                "y_mm, theta_deg"
            )


# ---------------------------------------------------------------------------------------------
# Loading


def _coerce(section: str, name: str, value: Any, annotation: Any) -> Any:
    """Coerce a TOML/CLI value to the field's annotated type, or raise naming the field."""
    origin = typing.get_origin(annotation)
    where = f"{section}.{name}"
    if annotation is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where} = {value!r} must be true or false")
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int | float) or int(value) != value:
            raise ConfigError(f"{where} = {value!r} must be an integer")
        return int(value)
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where} = {value!r} must be a number")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} = {value!r} must be a string")
        return value
    if origin is tuple:
        args = typing.get_args(annotation)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where} = {value!r} must be a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(section, name, v, args[0]) for v in value)
        if len(value) != len(args):
            raise ConfigError(f"{where} = {value!r} must have {len(args)} entries")
        return tuple(_coerce(section, name, v, a) for v, a in zip(value, args, strict=True))
    raise ConfigError(f"{where}: unsupported field type {annotation!r}")


def _section_types() -> dict[str, type]:
    hints = typing.get_type_hints(TaskSpec)
    return {f.name: hints[f.name] for f in dataclasses.fields(TaskSpec)}


def _build_section(section: str, cls: type, base: Any, values: Mapping[str, Any]) -> Any:
    hints = typing.get_type_hints(cls)
    allowed = [f.name for f in dataclasses.fields(cls)]
    updates = {}
    for key, value in values.items():
        if key not in allowed:
            raise ConfigError(f"unknown key {section}.{key}: allowed keys are {allowed}")
        updates[key] = _coerce(section, key, value, hints[key])
    try:
        return dataclasses.replace(base, **updates)
    except ConfigError:
        raise
    except (TypeError, ValueError) as e:  # pragma: no cover - defensive
        raise ConfigError(f"{section}: {e}") from e


def apply_overrides(task: TaskSpec, overrides: Mapping[str, Mapping[str, Any]]) -> TaskSpec:
    """Return `task` with `{section: {key: value}}` overrides applied (unknown names rejected)."""
    sections = _section_types()
    replaced = {}
    for section, values in overrides.items():
        if section not in sections:
            raise ConfigError(f"unknown section [{section}]: allowed sections are {list(sections)}")
        if not isinstance(values, Mapping):
            raise ConfigError(f"[{section}] must be a table of keys, got {values!r}")
        replaced[section] = _build_section(
            section, sections[section], getattr(task, section), values
        )
    return dataclasses.replace(task, **replaced)


def _parse_value(text: str) -> Any:
    """Parse the value of a `--set key=value` as TOML, falling back to a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_dotted(assignments: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Parse `["section.key=value", ...]` into `{section: {key: value}}`."""
    out: dict[str, dict[str, Any]] = {}
    for item in assignments:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like section.key=value")
        lhs, rhs = item.split("=", 1)
        parts = lhs.strip().split(".")
        if len(parts) != 2 or not all(parts):
            raise ConfigError(f"override {item!r}: the name must be section.key, got {lhs!r}")
        out.setdefault(parts[0], {})[parts[1]] = _parse_value(rhs.strip())
    return out


def builtin_config(name: str) -> Path:
    """Path of a built-in preset (`default`, `smoke`, `quick`, ...) shipped in mjxgrip.configs."""
    from importlib import resources

    path = resources.files("mjxgrip.configs") / f"{name}.toml"
    if not path.is_file():
        raise ConfigError(f"no built-in config named {name!r}")
    return Path(str(path))


def _read_overrides(task: TaskSpec, p: Path) -> TaskSpec:
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise ConfigError(f"config file {str(p)!r} cannot be read: {e.strerror or e}") from e
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        line = raw[: e.start].count(b"\n") + 1
        raise ConfigError(
            f"config file {str(p)!r} is not UTF-8 text: byte 0x{raw[e.start]:02x} at line {line} "
            f"(offset {e.start}) is {e.reason}; TOML files must be UTF-8"
        ) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config file {str(p)!r}: invalid TOML: {e}") from None
    return apply_overrides(task, data)


def load_task(path: str | Path | None = None, overrides: Sequence[str] = ()) -> TaskSpec:
    """Load a task: the built-in default task (the code defaults plus `configs/default.toml`),
    then the TOML file at `path` (overrides only), then `overrides`.

    Args:
      path: a TOML file of overrides, the name of a built-in preset (smoke, quick, cpu,
        cluster), or None for the built-in default task.
      overrides: `section.key=value` strings applied last.

    Raises:
      ConfigError: missing file, bad TOML, unknown section/key, or a value out of range.
    """
    task = _read_overrides(TaskSpec(), builtin_config("default"))
    if path is not None:
        p = Path(path)
        if not p.exists() and p.suffix == "" and "/" not in str(path):
            p = builtin_config(str(path))
        if not p.is_file():
            raise ConfigError(f"config file not found: {str(path)!r}")
        task = _read_overrides(task, p)
    if overrides:
        task = apply_overrides(task, parse_dotted(overrides))
    return task


def task_to_dict(task: TaskSpec) -> dict[str, dict[str, Any]]:
    """The resolved task as plain data (for JSON reports)."""
    return {
        f.name: {
            k: (list(v) if isinstance(v, tuple) else v)
            for k, v in dataclasses.asdict(getattr(task, f.name)).items()
        }
        for f in dataclasses.fields(task)
    }
