"""The planar MuJoCo world (issue 12, item 1): the model, the closed loop, and the
regression against the kinematic simulator (near-ideal actuators, instance by instance).

Skips without the optional ``physics`` extra. The full-test-set regression is ``slow``
(``pytest -m slow tests/test_physics_planar.py``); it needs the README's trained
checkpoints (``runs/readme``) and skips without them."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from blct import scenarios
from blct.physics import INSTALL_HINT, require_mujoco

ROOT = Path(__file__).resolve().parents[1]
BLCT = {s: ROOT / f"runs/readme/{s}-detached/checkpoints/best.pt" for s in scenarios.SCENARIOS}


def test_missing_mujoco_names_the_install_command(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "mujoco", None)  # import mujoco now raises
    with pytest.raises(ImportError, match="physics") as err:
        require_mujoco()
    assert INSTALL_HINT in str(err.value)
    assert compare_cli().main(["--world", "mujoco_planar", "--no-gifs"]) == 2
    assert INSTALL_HINT in capsys.readouterr().err


mujoco = pytest.importorskip("mujoco")

from blct.config import SimParams  # noqa: E402
from blct.physics.evaluate import eval_json, evaluate_method  # noqa: E402
from blct.physics.model import ActuatorParams, PlanarParams, mjcf  # noqa: E402
from blct.physics.planar import PlanarTeam, saturate  # noqa: E402
from blct.physics.regression import compare_worlds  # noqa: E402
from tests.cli_modules import compare_cli  # noqa: E402


@pytest.fixture(scope="module")
def left():
    return scenarios.test_set("left")


def test_model_has_the_team_and_the_walls(left):
    team = PlanarTeam(left[0])
    m = team.model
    assert m.nq == 5 and m.nu == 6
    assert m.body_mass[1:].tolist() == [2.0, 12.0, 12.0]
    assert m.ngeom == 1 + 3 + len(left[0].walls)  # floor, team, walls
    np.testing.assert_allclose(team.state(), left[0].start, atol=1e-12)
    assert not team.in_contact()  # the start is collision free


def test_link_holds_and_limits_hold(left):
    team = PlanarTeam(left[0], params=PlanarParams.preset("go1"))
    L = SimParams().team.link_length
    z = np.array([3.0, -2.0, 2.0, 1.5, -1.5])  # far beyond every limit
    for _ in range(5):
        zs, _ = team.step(z)
        c = team.robot_centres()
        assert abs(np.linalg.norm(c[0] - c[1]) - L) < 1e-9  # the hinges hold the link
    v = team.velocity()
    t = SimParams().team
    assert np.all(np.abs(v[:, 0]) <= t.vx_max + 1e-6) and np.all(np.abs(v[:, 1]) <= t.vy_max + 1e-6)
    np.testing.assert_allclose(zs, saturate(team.state(), z, SimParams()), rtol=0.2)


def test_driving_into_a_wall_is_a_contact(left):
    team = PlanarTeam(left[0], params=PlanarParams.preset("ideal"))
    hit = False
    for _ in range(100):  # full speed sideways in the payload frame until a wall
        _, hit = team.step(np.array([0.0, 0.4, 0.0, 0.0, 0.0]))
        if hit:
            break
    assert hit
    assert team.in_contact()


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="unknown method"):
        evaluate_method("dijkstra", "left", instances=1, progress=False)
    with pytest.raises(ValueError, match="workers"):
        evaluate_method("astar", "left", instances=1, workers=0, progress=False)
    with pytest.raises(ValueError, match="actuator preset"):
        PlanarParams.preset("stiff")
    with pytest.raises(ValueError, match="substeps"):
        PlanarParams(substeps=0)
    with pytest.raises(ValueError, match="tau_lin"):
        ActuatorParams(tau_lin=0.0)


def test_compare_cli_planar_world(tmp_path, capsys):
    cli = compare_cli()
    assert cli.main(["--world", "mujoco_planar", "--actuators", "stiff"]) == 2
    assert "unknown --actuators" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["--world", "gazebo"])
    out = tmp_path / "planar"
    assert cli.main(["--world", "mujoco_planar", "--scenarios", "left", "--methods", "astar",
                     "--instances", "1", "--splits", "standard", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["world"] == "mujoco_planar" and summary["split"] == "standard"
    assert summary["results"]["astar"]["left"]["success"] == 1.0
    for name in ("table1.md", "table1.csv", "table1.tex", "fig3_boxplots.png",
                 "per_instance/left-astar.json", "gifs/left-astar.gif"):
        assert (out / name).is_file(), name


def test_mjcf_compiles_for_every_scenario():
    for s in scenarios.SCENARIOS:
        lay = scenarios.generate(s, np.random.default_rng(0))
        m = mujoco.MjModel.from_xml_string(mjcf(lay))
        assert m.ngeom == 4 + len(lay.walls)


def test_regression_planner_matches_kinematic_world(left):
    """A* through the shared tracker: same outcome, paths within a few millimetres."""
    r = compare_worlds("astar", "left", left[:2])
    assert r["same_outcome"].all(), r
    assert r["kinematic_success"] == 1.0
    assert r["max_position_error"].max() < 0.002, r["max_position_error"]
    assert r["max_heading_error"].max() < 0.02, r["max_heading_error"]


def test_regression_onboard_controller_matches_kinematic_world(tmp_path):
    """An untrained policy through blct.controller (commands at the limits, into walls):
    the same outcome in both worlds. Its trajectories are not compared: a random policy
    at its limits turns millimetres into decimetres within a few steps."""
    from tests.controller_cases import IDEAL, make_checkpoint

    ckpt = make_checkpoint(tmp_path / "random.pt", IDEAL)
    r = compare_worlds("blct", "left", scenarios.test_set("left")[:3], ckpt)
    assert r["same_outcome"].all(), r


def test_lower_level_can_be_told_another_world(tmp_path):
    from tests.controller_cases import GO1_ROBUST, make_checkpoint

    ckpt = make_checkpoint(tmp_path / "go1.pt", GO1_ROBUST)
    lay = scenarios.test_set("left")[:1]
    result, info = evaluate_method("blct", "left", ckpt, PlanarParams.preset("ideal"),
                                   layouts=lay, progress=False, lower_world="ideal")
    assert info["lower_world"] == "ideal" and result.success.size == 1
    with pytest.raises(ValueError, match="locomotion preset"):
        evaluate_method("blct", "left", ckpt, layouts=lay, progress=False, lower_world="mud")
    from blct.experiments.methods import method_factory

    with pytest.raises(ValueError, match="onboard"):  # the PPO policy's rows are the sim's
        method_factory("blct", "left", lay, ckpt, lower_world="ideal")


@pytest.mark.skipif(not BLCT["left"].is_file(), reason="needs runs/readme/left-detached")
def test_regression_trained_blct_matches_kinematic_world(left):
    r = compare_worlds("blct", "left", left[:5], BLCT["left"])
    assert r["same_outcome"].all(), r
    assert np.median(r["max_position_error"]) < 0.01, r["max_position_error"]


def test_eval_json_has_the_kinematic_form(tmp_path, left):
    result, info = evaluate_method("astar", "left", layouts=left[:2], progress=False)
    out = eval_json(result, "astar", info)
    json.dumps(out, allow_nan=False)
    for key in ("scenario", "success_rate", "collision_rate", "timeout_rate",
                "execution_time_s", "path_length_m", "min_clearance_m", "per_instance"):
        assert key in out
    for key in ("success", "collision", "execution_time_s", "path_length_m", "solvable"):
        assert len(out["per_instance"][key]) == 2
    assert out["world"] == "mujoco_planar" and out["per_instance"]["success"] == [True, True]


@pytest.mark.slow
@pytest.mark.parametrize("scenario", scenarios.SCENARIOS)
def test_regression_full_test_set(scenario):
    """docs/physics.md "MuJoCo planar world": ≥ 98 % same outcome on the whole test set."""
    if not BLCT[scenario].is_file():
        pytest.skip(f"needs {BLCT[scenario]}")
    r = compare_worlds("blct", scenario, scenarios.test_set(scenario), BLCT[scenario])
    assert r["agreement"] >= 0.98, r
    assert np.median(r["max_position_error"]) < 0.01
