"""Config loading, overrides and the command line's error handling."""

from __future__ import annotations

import json

import pytest

from mjxgrip import cli, config


def test_builtin_default_task_and_presets():
    t = config.load_task()
    assert t == config.load_task("default")
    assert t.vision.theta_step_deg == 10.0  # configs/default.toml on top of the code defaults
    for name in ("smoke", "quick", "cpu", "cluster"):
        assert isinstance(config.load_task(name), config.TaskSpec)
    hash(t)  # specs are hashable: valid static arguments


def test_file_and_dotted_overrides(tmp_path):
    f = tmp_path / "task.toml"
    f.write_text('[finger]\ncut = "flat"\nforce_n = 15\n[perturb]\ntheta_deg = [-6, 6, 5]\n')
    t = config.load_task(f, ["finger.force_n=12.5", 'sim.cone="pyramidal"'])
    assert t.finger.cut == "flat" and t.finger.force_n == 12.5
    assert t.perturb.theta_deg == (-6.0, 6.0, 5)
    assert t.sim.cone == "pyramidal"
    d = config.task_to_dict(t)
    assert json.loads(json.dumps(d))["finger"]["force_n"] == 12.5


@pytest.mark.parametrize(
    "text,match",
    [
        ("[finger]\nbogus = 1\n", "unknown key finger.bogus"),
        ("[nosuch]\na = 1\n", r"unknown section \[nosuch\]"),
        ("[finger]\nforce_n = 'strong'\n", "finger.force_n"),
        (
            "[sim]\ntimestep_s = 0.5\n",
            r"sim.timestep_s = 0.5 is out of range: allowed \[0.0001, 0.0015\]",
        ),
        ("[finger]\ncut = 'round'\n", "finger.cut"),
        ("[perturb]\ny_mm = [3, -3, 5]\n", "perturb.y_mm"),
        ("[align]\ntarget_rate = 1.5\n", "align.target_rate"),
        ("[sim]\nimpratio = nan\n", "sim.impratio"),
        (
            "[optimize]\nreselect_candidates = 1\n",
            r"optimize.reselect_candidates = 1 is out of range: allowed \[2, 100000\]",
        ),
        (
            "[vision]\nruntime_backend = 'gpu'\n",
            r"vision.runtime_backend = 'gpu' is not allowed: choose one of \['opencv', 'jax'\]",
        ),
        ("[finger\n", "invalid TOML"),
        ("[finger]\nforce_n = 0\n", r"finger.force_n = 0.0 is out of range: allowed \(0, 200\] N"),
        ("[finger]\nforce_n = -5\n", r"finger.force_n = -5.0 is out of range"),
        ("[part]\nsymmetry = 'round'\n", r"part.symmetry = 'round' is not allowed"),
        (
            "[part]\nsymmetry = 'n-fold'\n",
            r"part.symmetry_order = 1 is out of range for part.symmetry = 'n-fold': allowed "
            r"\[2, 360\]",
        ),
        (
            "[part]\nsymmetry = 'axial'\nsymmetry_order = 4\n",
            r"part.symmetry_order = 4 is only used with part.symmetry = 'n-fold'",
        ),
        ("[part]\nallow_multiple_bodies = 1\n", "part.allow_multiple_bodies = 1 must be true or"),
    ],
)
def test_bad_config_names_the_field(tmp_path, text, match):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(config.ConfigError, match=match):
        config.load_task(f)


def test_part_symmetry_keys():
    t = config.load_task(None, ['part.symmetry="n-fold"', "part.symmetry_order=6"])
    assert (t.part.symmetry, t.part.symmetry_order) == ("n-fold", 6)
    assert config.TaskSpec().part.symmetry == "none"  # the default lever has no symmetry
    assert config.TaskSpec().part.allow_multiple_bodies is False


def test_zero_force_refused_on_the_command_line(tmp_path, capsys):
    rc = cli.main(["align", "--set", "finger.force_n=0", "--out", str(tmp_path / "o")])
    assert rc == 2
    assert "finger.force_n = 0.0 is out of range: allowed (0, 200]" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # refused before anything ran


def test_jaws_narrower_than_the_part_refused_before_any_simulation(tmp_path, capsys):
    """The default lever is 37 mm long along the closing axis: jaws opening to 30 mm cannot
    start a grasp; `mjxgrip align` says so before building the scene."""
    rc = cli.main(["align", "--set", "finger.stroke_mm=30", "--out", str(tmp_path / "o")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "finger.stroke_mm = 30.0" in err and "jawdist_mm + stroke_mm > 37 mm" in err
    assert not (tmp_path / "o" / "metrics.json").exists()


def test_bad_overrides_and_missing_file(tmp_path):
    with pytest.raises(config.ConfigError, match="not found"):
        config.load_task(tmp_path / "missing.toml")
    with pytest.raises(config.ConfigError, match="section.key=value"):
        config.load_task(None, ["finger_force"])
    with pytest.raises(config.ConfigError, match="unknown key finger.forse_n"):
        config.load_task(None, ["finger.forse_n=3"])
    with pytest.raises(config.ConfigError, match="part.path"):
        config.load_task(None, ['part.kind="mesh"'])


def test_missing_part_file_is_a_clear_error(tmp_path, capsys):
    rc = cli.main(
        [
            "align",
            "--set",
            'part.kind="mesh"',
            "--set",
            f'part.path="{tmp_path / "nope.stl"}"',
            "--out",
            str(tmp_path / "o"),
        ]
    )
    assert rc == 2
    err = capsys.readouterr().err
    assert "part.path" in err and "nope.stl" in err


def test_cli_rejects_unknown_key(tmp_path, capsys):
    rc = cli.main(["align", "--set", "finger.nope=1", "--out", str(tmp_path)])
    assert rc == 2
    assert "unknown key finger.nope" in capsys.readouterr().err


def test_cli_align_smoke_writes_outputs(tmp_path):
    out = tmp_path / "align"
    rc = cli.main(["align", "smoke", "--quiet", "--out", str(out)])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["num_grasps"] == 27 and m["engine"] == "c"
    assert m["config"]["perturb"]["x_mm"] == [-2.0, 2.0, 3]
    # the V-groove aligns the nominal grasp and some of the grid
    assert 0 < m["alignment_rate"] <= 1 and m["status_counts"]["success"] > 0
    for f in ("outcome_map.png", "outcomes.csv", "finger.stl"):
        assert (out / f).stat().st_size > 0
    rows = (out / "outcomes.csv").read_text().splitlines()
    assert len(rows) == 28
    # every final error: x, y, yaw, tilt and the in-hand height (vs the nominal grasp, and as is)
    header = rows[0].split(",")
    for col in ("err_x_mm", "err_y_mm", "err_theta_deg", "err_tilt_deg", "err_z_mm"):
        assert col in header
    nominal = dict(zip(header, rows[1 + 13].split(","), strict=True))  # the grid's centre
    assert float(nominal["err_z_mm"]) == 0.0 and nominal["status"] == "success"
    # the part hangs from the fingers: its bottom (origin) below the hand's grasp height
    assert -8.0 < float(nominal["z_in_hand_mm"]) < 1.0
    # the reported box is the first of the listed maximal boxes; the lever has no symmetry
    assert m["capability_box_ties"][0] == m["capability_box"]
    assert m["symmetry"]["detected"] == "none" and "note" not in m["symmetry"]


@pytest.mark.parametrize(
    "data,match",
    [
        (b"[finger]\nforce_n = 12 # \xe9t\xe9\n", r"not UTF-8 text: byte 0xe9 at line 2"),
        (b"\xff\xfe[\x00f\x00", r"not UTF-8 text: byte 0xff at line 1"),
        (b"[finger]\nforce_n = = 3\n", r"invalid TOML"),
    ],
)
def test_undecodable_config_names_the_file_and_the_problem(tmp_path, capsys, data, match):
    f = tmp_path / "latin1.toml"
    f.write_bytes(data)
    with pytest.raises(config.ConfigError, match=match) as e:
        config.load_task(f)
    assert str(f) in str(e.value)
    assert cli.main(["align", str(f), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert str(f) in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("key", ["perturb.seed", "vision.seed", "optimize.seed"])
@pytest.mark.parametrize("value", [-1, 2**32, 2**70])
def test_seeds_are_range_checked(key, value):
    with pytest.raises(
        config.ConfigError, match=rf"{key} = {value} is out of range: allowed \[0, "
    ):
        config.load_task(None, [f"{key}={value}"])
    assert getattr(config.load_task(None, [f"{key}={2**32 - 1}"]), key.split(".")[0]).seed > 0


def test_grid_and_generation_sizes_are_limited():
    with pytest.raises(config.ConfigError, match=r"perturb.x_mm, y_mm, theta_deg: .*1001 x 1001"):
        config.load_task(None, ["perturb.x_mm=[-1, 1, 1001]", "perturb.y_mm=[-1, 1, 1001]"])
    # within the grid limit, but too many rollouts per generation: the message names the keys
    with pytest.raises(config.ConfigError, match=r"optimize.population x .* = 100000 x"):
        config.load_task(None, ["optimize.population=100000"])
    # the auto population (0; 9 for 6 dimensions, as mjxgrip.optimize picks it) is counted too
    from mjxgrip import optimize

    assert optimize.population_size(config.OptimizeSpec(population=0), 6) == 9
    with pytest.raises(config.ConfigError, match=r"= 9 x \(495 \+ 10000000\)"):
        config.load_task(None, ["optimize.population=0", "align.num_compensation_grasps=10000000"])
    t = config.load_task(None, ["perturb.theta_deg=[-15, 15, 201]", "optimize.population=64"])
    assert t.perturb.theta_deg[2] == 201
