"""A Go2 model without a ground plane (a published robot file, its floor left to a scene file) gets one."""

from __future__ import annotations

import logging
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np
import pytest

from masq_deploy.cli import main
from masq_deploy.config import load_robot_config
from masq_deploy.drivers.mujoco_sim import BUNDLED_MODEL, Go2Sim
from masq_deploy.drivers.mujoco_sim.model_map import ADDED_FLOOR, load_go2_model

LOGGER = "masq_deploy.drivers.mujoco_sim.model_map"
ZEROS = np.zeros(12)


@pytest.fixture(scope="module")
def robot():
    return load_robot_config("go2")


def floorless(tmp_path: Path, *, robot_collision: tuple[int, int] | None = None) -> Path:
    """Write the bundled MJCF without its floor geom.

    The file's only asset is a builtin checker texture and its material, both declared inline, so the copy
    loads from any directory without copying anything beside it.

    Args:
        tmp_path: Where the copy goes.
        robot_collision: (contype, conaffinity) for the robot's colliding geoms, e.g. (1, 1) as Menagerie's
            collision class sets them; the bundled (0, 1) when None.
    """
    tree = ET.parse(BUNDLED_MODEL)
    root = tree.getroot()
    world = root.find("worldbody")
    world.remove(world.find("geom[@name='floor']"))
    if robot_collision is not None:
        geom = root.find("./default/default[@class='go2']/geom")
        geom.set("contype", str(robot_collision[0]))
        geom.set("conaffinity", str(robot_collision[1]))
    path = tmp_path / "go2_no_floor.xml"
    tree.write(path)
    return path


def hold_standing(sim: Go2Sim, seconds: float = 1.0) -> None:
    """Reset standing and hold the default pose with the config's stand gains for ``seconds``."""
    gains = sim.robot.gains
    sim.reset("standing")
    sim.set_command(sim.robot.joints.default_pos, ZEROS, np.full(12, gains.stand_kp), np.full(12, gains.stand_kd),
                    ZEROS)
    sim.step(round(seconds / sim.physics_dt))


def test_a_model_without_ground_gets_a_floor_at_zero_and_a_warning(robot, tmp_path, caplog):
    path = floorless(tmp_path)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        model, _ = load_go2_model(robot, path)
    floor = model.geom(ADDED_FLOOR)
    assert floor.type[0] == mujoco.mjtGeom.mjGEOM_PLANE and floor.bodyid[0] == 0
    np.testing.assert_array_equal(floor.pos, [0.0, 0.0, 0.0])
    assert (floor.contype[0], floor.conaffinity[0], floor.condim[0]) == (1, 1, 3)
    np.testing.assert_allclose(floor.friction, [1.0, 0.005, 0.0001])
    # The bundled floor swapped for the added one: no other geom came or went.
    assert model.ngeom == mujoco.MjModel.from_xml_path(str(BUNDLED_MODEL)).ngeom
    warnings = [r for r in caplog.records if r.name == LOGGER and r.levelno == logging.WARNING]
    assert len(warnings) == 1
    msg = warnings[0].getMessage()
    assert "\n" not in msg and msg.startswith(f"{path}: no ground plane") and "z = 0" in msg


@pytest.mark.parametrize("robot_collision", [None, (1, 1)], ids=["bundled-flags", "menagerie-flags"])
def test_the_robot_stands_on_the_added_floor_and_falls_through_without_it(robot, tmp_path, robot_collision):
    path = floorless(tmp_path, robot_collision=robot_collision)
    sim = Go2Sim(robot, path)
    hold_standing(sim)
    assert 0.25 <= sim.ground_truth().base_pos[2] <= 0.34

    # Before the fix: the same file compiled as it is, from the same standing state, falls forever.
    raw = mujoco.MjModel.from_xml_path(str(path))
    assert raw.ngeom == sim.model.ngeom - 1
    data = mujoco.MjData(raw)
    sim.reset("standing")
    data.qpos[:] = sim.data.qpos
    mujoco.mj_step(raw, data, nstep=500)
    assert data.qpos[sim.map.base_qpos_adr + 2] < -1.0


def test_the_bundled_model_keeps_its_floor_and_warns_nothing(robot, caplog):
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        model, _ = load_go2_model(robot)
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, ADDED_FLOOR) == -1
    assert model.ngeom == mujoco.MjModel.from_xml_path(str(BUNDLED_MODEL)).ngeom
    assert model.geom("floor").bodyid[0] == 0
    assert not [r for r in caplog.records if r.name == LOGGER]


def test_evaluate_runs_the_table_on_another_model(tmp_path, capsys):
    path = floorless(tmp_path)
    assert main(["evaluate", "--model", str(path), "--scenario", "zero"]) == 0
    out = capsys.readouterr().out
    assert "lockstep evaluation of" in out and "3/3 rows pass" in out, out
    assert f"fake robot model: {path}" in out, out


def test_evaluate_refuses_a_model_that_is_not_there(tmp_path, capsys):
    missing = tmp_path / "nope.xml"
    assert main(["evaluate", "--model", str(missing), "--scenario", "zero"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"--model: no such file {missing}" in err, err
