from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from dmarl import config as c
from dmarl.errors import ConfigError


@pytest.mark.parametrize("name", list(c.PRESETS))
def test_presets_validate_and_round_trip(name: str) -> None:
    cfg = c.preset(name)
    assert c.from_dict(c.to_dict(cfg)) == cfg


def test_paper_boxes_is_the_papers_flight() -> None:
    cfg = c.preset("paper-boxes")
    assert (cfg.grid.rows, cfg.grid.cols, cfg.grid.cell_m) == (3, 3, 0.5)
    assert cfg.camera.tilt_deg == 45.0
    assert len(cfg.drones) == 2
    faces = {d.face for d in cfg.drones}
    assert faces in ({"+x", "+y"}, {"+x", "-y"}, {"-x", "+y"}, {"-x", "-y"})  # adjacent faces
    assert c.preset("house").grid.rows == 5 and len(c.preset("house").drones) == 4


def test_every_field_has_a_default_and_a_docstring() -> None:
    import ast
    import inspect
    import itertools

    tree = ast.parse(inspect.getsource(c))
    classes = {n.name: n for n in tree.body if isinstance(n, ast.ClassDef)}
    for cls in (
        c.GridConfig,
        c.CameraConfig,
        c.SceneConfig,
        c.BoxSpec,
        c.DroneConfig,
        c.RewardConfig,
        c.EpisodeConfig,
        c.SafetyLimits,
        c.MissionConfig,
    ):
        body = classes[cls.__name__].body
        documented = {
            stmt.target.id
            for stmt, nxt in itertools.pairwise(body)
            if isinstance(stmt, ast.AnnAssign)
            and isinstance(stmt.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        }
        for f in dataclasses.fields(cls):
            assert f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING, (
                f.name
            )
            assert f.name in documented, f"{cls.__name__}.{f.name} has no docstring"


def test_unknown_key_is_rejected_naming_the_key_and_allowed_ones() -> None:
    with pytest.raises(ConfigError, match=r"grid\.rowz.*rows, cols, cell_m"):
        c.from_dict({"grid": {"rowz": 4}})


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        ({"reward": {"existing": "both"}}, "reward.existing.*picture, database"),
        ({"reward": {"illegal_rule": "bounce"}}, "reward.illegal_rule.*stay, terminate"),
        ({"grid": {"rows": 0}}, "grid.rows"),
        ({"grid": {"rows": "three"}}, "grid.rows.*integer"),
        ({"camera": {"tilt_deg": 95}}, "camera.tilt_deg"),
        ({"drones": [{"name": "a", "face": "top"}]}, r"drones\[a\]\.face.*\+x, -x, \+y, -y"),
        ({"preset": "castle"}, "unknown preset 'castle'.*paper-boxes, patchy, house, tiny"),
        (
            {"scene": {"boxes": [{"center": [float("nan"), 0.0, 0.5], "size": [1.0, 1.0, 1.0]}]}},
            r"scene\.boxes\[0\].*finite",
        ),
        (
            {"scene": {"boxes": [{"center": [0.0, float("-inf"), 0.5], "size": [1.0, 1.0, 1.0]}]}},
            r"scene\.boxes\[0\].*finite",
        ),
        ({"scene": {"ground_size_m": float("inf")}}, "scene.ground_size_m"),
    ],
)
def test_bad_values_are_rejected_with_the_allowed_values(data: dict[str, object], needle: str) -> None:
    with pytest.raises(ConfigError, match=needle):
        c.from_dict(data)


def _float_keys() -> list[tuple[str, str]]:
    import dataclasses
    import typing

    hints = typing.get_type_hints(c.MissionConfig)
    out = []
    for table in dataclasses.fields(c.MissionConfig):
        tp = hints[table.name]
        if dataclasses.is_dataclass(tp):
            out += [(table.name, k) for k, t in typing.get_type_hints(tp).items() if t is float]
    return out


@pytest.mark.parametrize(("table", "key"), _float_keys())
@pytest.mark.parametrize("value", [float("inf"), float("-inf"), float("nan")])
def test_no_number_setting_takes_inf_or_nan(table: str, key: str, value: float) -> None:
    # +inf passed the "> 0" checks and ended in a traceback where the config is hashed
    with pytest.raises(ConfigError, match=rf"{table}\.{key}: {value}; expected a finite number"):
        c.from_dict({table: {key: value}})


def test_the_float_keys_walked_include_the_lengths() -> None:
    assert {("grid", "cell_m"), ("camera", "standoff_m"), ("scene", "pose_jitter_m")} <= set(_float_keys())


@pytest.mark.parametrize(("table", "key"), [("grid", "cell_m"), ("camera", "standoff_m")])
def test_lengths_beyond_a_kilometre_are_refused(table: str, key: str) -> None:
    c.from_dict({table: {key: 1000.0}})
    needle = rf"{table}\.{key}: expected a positive number of metres up to 1000$"
    with pytest.raises(ConfigError, match=needle):
        c.from_dict({table: {key: 1e308}})  # used to overflow the renderer's pixel arithmetic


GRID_LIMIT = r"grid\.rows/grid\.cols: expected integers 1\.\.1000$"
PICTURE_LIMIT = r"camera\.width/height: expected 16\.\.4096 pixels$"


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        ({"grid": {"rows": 100_000, "cols": 100_000}}, GRID_LIMIT),
        ({"grid": {"rows": 2, "cols": 1001}}, GRID_LIMIT),
        ({"camera": {"width": 100_000, "height": 100_000}}, PICTURE_LIMIT),
        ({"camera": {"height": 4097}}, PICTURE_LIMIT),
    ],
)
def test_a_grid_or_picture_too_large_for_the_memory_is_refused(data: dict[str, object], needle: str) -> None:
    # a 100000 x 100000 grid or picture ended `dmarl fly` in a MemoryError traceback
    with pytest.raises(ConfigError, match=needle):
        c.from_dict(data)
    c.from_dict({"grid": {"rows": 1000, "cols": 1000}, "camera": {"width": 4096, "height": 4096}})


@pytest.mark.parametrize("max_visit", [10**23, 2**63, c.MAX_VISIT + 1])
def test_a_visit_scale_past_its_bound_is_refused_when_the_config_loads(max_visit: int) -> None:
    # 10**23 passed, and `dmarl fly`, `evaluate` and `train` ended in an OverflowError traceback
    # at the first observation (numpy's minimum of an int64 array and a Python int past int64)
    with pytest.raises(ConfigError, match=r"reward\.max_visit: expected an integer 1 \.\. 10{18}$"):
        c.from_dict({"reward": {"max_visit": max_visit}})
    cfg = c.from_dict({"reward": {"max_visit": c.MAX_VISIT}})
    from dmarl.core import grid

    obs = grid.encode_observation((0, 0), np.full((3, 3), 5, dtype=np.int64), cfg.reward.max_visit)
    assert obs.shape == (18,) and np.isfinite(obs).all()


@pytest.mark.parametrize("name", ["dmarl", "a/b", "bad name", "", "-lead", ".hidden", "drone\n0"])
def test_a_drone_name_that_cannot_prefix_a_topic_is_refused_when_the_config_loads(name: str) -> None:
    """Not at the recording's first write, after take-off (it left a 0-step recording)."""
    with pytest.raises(ConfigError, match=r"drones\[\]\.name: .*letters, digits"):
        c.from_dict({"drones": [{"name": name, "face": "+x"}]})


@pytest.mark.parametrize("name", ["d", "drone_0", "Bebop-2.left", "_x", "0"])
def test_drone_names_the_recorder_takes_are_accepted(name: str) -> None:
    assert c.from_dict({"drones": [{"name": name, "face": "+x"}]}).agents == (name,)


def test_toml_loading(tmp_path: Path) -> None:
    p = tmp_path / "m.toml"
    p.write_text('preset = "tiny"\nseed = 7\n[grid]\nrows = 3\n[[drones]]\nname = "a"\nface = "-x"\n')
    cfg = c.load_toml(p)
    assert cfg.seed == 7 and cfg.grid.rows == 3 and cfg.grid.cols == 3  # cols kept from tiny
    assert [d.name for d in cfg.drones] == ["a"]
    with pytest.raises(ConfigError, match="not found"):
        c.load_toml(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("grid = [")
    with pytest.raises(ConfigError, match="not valid TOML"):
        c.load_toml(bad)


def test_the_safety_limits_are_set_in_the_mission_toml_and_bad_ones_refused(tmp_path: Path) -> None:
    # they could not be set at all: `[safety]` was an unknown key, every real drone flew the defaults
    p = tmp_path / "m.toml"
    p.write_text('preset = "tiny"\n[safety]\nmax_altitude_m = 3\ntakeoff_battery_pct = 70.0\n')
    cfg = c.load_toml(p)
    assert cfg.safety.max_altitude_m == 3.0 and cfg.safety.takeoff_battery_pct == 70.0
    assert cfg.safety.land_battery_pct == c.SafetyLimits().land_battery_pct  # the rest: the defaults
    assert c.from_recorded_dict(c.to_dict(cfg)) == cfg
    old = c.to_dict(c.preset("tiny"))
    del old["safety"]  # a recording made before the section existed
    assert c.from_recorded_dict(old).safety == c.SafetyLimits()
    for table, match in (
        ({"max_altitude_m": 0.3}, "safety.min/max_altitude_m: expected 0 <= min < max"),
        ({"min_altitude_m": -1.0}, "safety.min/max_altitude_m"),
        ({"max_speed_m_s": 0.0}, "safety.max_speed_m_s/max_vertical_speed_m_s: expected positive"),
        ({"max_vertical_speed_m_s": -0.5}, "safety.max_speed_m_s/max_vertical_speed_m_s"),
        ({"land_battery_pct": 60.0}, "safety.land_battery_pct/takeoff_battery_pct: expected 0 <= land"),
        ({"takeoff_battery_pct": 120.0}, "safety.land_battery_pct/takeoff_battery_pct"),
        ({"command_timeout_s": 0.0}, "safety.command_timeout_s: expected a positive number of seconds"),
        ({"max_altitude_m": float("inf")}, "safety.max_altitude_m"),
        ({"max_alt": 3.0}, "unknown config key safety.max_alt: allowed keys are min_altitude_m"),
    ):
        with pytest.raises(ConfigError, match=match):
            c.from_dict({"preset": "tiny", "safety": table})
    with pytest.raises(ConfigError, match=r"safety\.land_timeout_s: expected a finite number"):
        c.SafetyLimits(land_timeout_s=float("inf")).validate()  # an endless watchdog


def test_a_recorded_config_without_the_objective_key_was_flown_under_the_papers_reward() -> None:
    data = c.to_dict(c.preset("tiny"))
    del data["reward"]["objective"], data["reward"]["step_cost"]
    assert c.from_recorded_dict(data).reward.objective == "paper"
    assert c.from_dict(data).reward.objective == "features"  # a hand-written file gets today's default
    whole = c.to_dict(c.preset("tiny"))
    assert c.from_recorded_dict(whole) == c.preset("tiny")


def test_no_fly_cells_are_validated_and_resolved() -> None:
    base = c.to_dict(c.preset("tiny"))
    base["drones"][0]["no_fly"] = [[-1, -1]]
    cfg = c.from_dict(base)
    assert cfg.drones[0].no_fly_cells(cfg.grid) == frozenset({(1, 2)})
    base["drones"][0]["no_fly"] = [[5, 0]]
    with pytest.raises(ConfigError, match=r"drones\[drone_0\]\.no_fly\[0\]"):
        c.from_dict(base)
    base["drones"][0]["no_fly"] = [[-1, 0]]  # the start cell
    with pytest.raises(ConfigError, match="cells other than the start"):
        c.from_dict(base)


def test_scene_seed_defaults_to_the_mission_seed() -> None:
    cfg = c.preset("tiny").replace(seed=7)
    assert cfg.scene_seed == 7
    pinned = cfg.replace(scene=dataclasses.replace(cfg.scene, seed=3))
    assert pinned.scene_seed == 3 and c.from_dict(c.to_dict(pinned)) == pinned


def test_the_survey_example_is_patchy_without_a_picture_budget() -> None:
    cfg = c.load_toml(Path(__file__).resolve().parent.parent / "docs" / "examples" / "survey.toml")
    assert cfg.preset == "patchy" and cfg.episode.max_pictures == 0
    assert cfg.replace(episode=c.preset("patchy").episode) == c.preset("patchy")


def test_safety_limits_within_a_cap_keep_the_stricter_of_each() -> None:
    from dmarl.config import SafetyLimits

    cap = SafetyLimits()
    mission = SafetyLimits(
        min_altitude_m=1.0,  # stricter than the cap's 0.5: kept
        max_altitude_error_m=0.0,  # 0: not compared, looser than any margin
        takeoff_battery_pct=40.0,
        command_timeout_s=90.0,
        max_distance_m=20.0,
    )
    kept, said = mission.within(cap)
    assert kept == SafetyLimits(min_altitude_m=1.0)
    assert said == (
        "safety.max_altitude_error_m 0 held to 0.5",
        "safety.max_distance_m 20 held to 10",
        "safety.takeoff_battery_pct 40 held to 50",
        "safety.command_timeout_s 90 held to 30",
    )
    assert SafetyLimits(max_altitude_error_m=0.3).within(SafetyLimits(max_altitude_error_m=0.0)) == (
        SafetyLimits(max_altitude_error_m=0.3),
        (),
    )
    assert cap.within(cap) == (cap, ())
