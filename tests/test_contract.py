"""The policy contract: defaults, validation, the joint map and the temporal director."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from masq_deploy.config import load_robot_config
from masq_deploy.contract import PolicyContract, PolicySection, load_policy_spec
from masq_deploy.errors import ConfigError, ContractError
from masq_deploy.joints import JointMap
from masq_deploy.runtime.gait import Commands, GaitClock


def test_default_contract_is_the_papers_35_dim_layout() -> None:
    c = PolicyContract()
    assert c.obs_dim == 35 and c.num_agents == 4 and c.act_dim == 3
    sl = c.term_slices()
    assert sl["director"] == slice(12, 13) and sl["commands"] == slice(16, 31) and sl["agent_id"] == slice(34, 35)


def test_single_agent_default_is_45_dims() -> None:
    c = PolicyContract(policy=PolicySection(kind="single_agent"))
    assert c.obs_dim == 45 and c.num_agents == 1 and c.act_dim == 12


def test_contract_json_round_trip() -> None:
    c = PolicyContract()
    assert PolicyContract.from_json(c.to_json(), "x") == c


def test_contract_json_errors_are_contract_errors() -> None:
    with pytest.raises(ContractError, match="not valid JSON"):
        PolicyContract.from_json("{", "f.onnx")
    with pytest.raises(ContractError, match=r"f.onnx: policy.kind: expected one of 'multi_agent', 'single_agent'"):
        PolicyContract.from_json('{"policy": {"kind": "swarm"}}', "f.onnx")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('[[observation]]\nterm = "dof_pos"\nsize = 4\n', r"observation\[0\].size: expected 3 for 'dof_pos'"),
        ('[[observation]]\nterm = "velocity"\n', r"observation\[0\].term: expected one of"),
        (
            '[policy]\nkind = "single_agent"\n[[observation]]\nterm = "agent_id"\n',
            r"observation\[0\].term: expected a term available to a single_agent policy",
        ),
        ('[policy]\nleg_order = ["FL", "FL", "RL", "RR"]\n', r"policy.leg_order: expected a permutation"),
        ('[gait]\ndefault = "gallop"\n', r"gait.default: expected one of the gaits"),
        (
            "[action.default_pos]\nFL = [0.1, 0.8]\nFR = [0,0,0]\nRL = [0,0,0]\nRR = [0,0,0]\n",
            r"action.default_pos.FL: expected 3 values",
        ),
        (
            '[commands]\nnames = ["a", "b"]\n',
            r"commands.scales: expected a list of 2 values \(one per entry of names\), got 15",
        ),
    ],
)
def test_bad_spec_names_file_and_key(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "spec.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message) as info:
        load_policy_spec(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize(("dt", "hz", "ticks"), [(0.02, 500, 10), (0.02, 50, 1), (0.01, 500, 5), (0.001, 200, 1)])
def test_ticks_per_step_is_dt_in_command_ticks_and_at_least_one(dt: float, hz: int, ticks: int) -> None:
    assert PolicySection(dt=dt).ticks_per_step(hz) == ticks


def test_sdk_policy_sdk_is_identity_and_fl_hip_reads_sdk_3() -> None:
    robot = load_robot_config("go2")
    jm = JointMap.build(robot, PolicyContract())
    sdk = np.arange(12.0)
    assert np.array_equal(jm.to_sdk(jm.to_policy(sdk)), sdk)
    assert jm.to_policy(sdk)[0] == 3.0  # policy leg 0 is FL; its hip is motor 3
    assert list(jm.policy_to_sdk) == robot.joint_map.policy_to_sdk
    assert list(jm.leg_policy_to_sdk) == [1, 0, 3, 2]  # feet: policy [FL, FR, RL, RR] <- SDK [1, 0, 3, 2]


def test_joint_map_follows_a_custom_leg_order() -> None:
    robot = load_robot_config("go2")
    c = PolicyContract(policy=PolicySection(leg_order=["FR", "FL", "RR", "RL"]))
    jm = JointMap.build(robot, c)
    assert list(jm.policy_to_sdk) == list(range(12))  # that leg order is the SDK's own


@pytest.mark.parametrize(
    ("gait", "offsets"),
    [
        ("trot", [0.5, 0.0, 0.0, 0.5]),
        ("pace", [0.5, 0.0, 0.5, 0.0]),
        ("bound", [0.5, 0.5, 0.0, 0.0]),
        ("pronk", [0.0, 0.0, 0.0, 0.0]),
    ],
)
def test_director_for_the_four_gaits_at_known_times(gait: str, offsets: list[float]) -> None:
    c = PolicyContract()
    assert c.leg_phase_offsets(gait) == offsets
    clock = GaitClock(c, gait)
    # 2 Hz at dt 0.02: after 3 policy steps g = 0.12 cycles.
    for _ in range(3):
        clock.advance()
    assert clock.clock == pytest.approx(0.12)
    expected = [math.sin(2 * math.pi * (0.12 + d)) for d in offsets]
    assert np.allclose(clock.director(), expected)
    # a full period later the director repeats
    for _ in range(25):
        clock.advance()
    assert np.allclose(clock.director(), expected)


def test_trot_pairs_diagonal_legs_in_stance() -> None:
    clock = GaitClock(PolicyContract(), "trot")
    stance = clock.expected_stance()  # g = 0: FR and RL at phase 0 (stance), FL and RR at 0.5 (swing)
    assert list(stance) == [False, True, True, False]


def test_commands_clip_to_range_and_follow_the_gait() -> None:
    c = PolicyContract()
    cmd = Commands(c)
    assert cmd.set("lin_vel_x", 5.0) == 1.0
    cmd.apply_gait("bound")
    assert cmd.get("gait_phase") == 0.0 and cmd.get("gait_offset") == 0.5
    assert cmd.scaled()[0] == pytest.approx(2.0)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"policy": {"kind": "multi_agent", "joint_order": [f"{leg}_{j}_joint" for leg in ("FL", "FR", "RL", "RR")
                                                             for j in ("hip", "thigh", "calf")]}},
         "policy.joint_order: expected no joint_order for a multi_agent policy"),
        ({"policy": {"kind": "single_agent", "joint_order": ["FL_hip_joint"] * 12}},
         "policy.joint_order: expected each of the 12 joints once"),
        ({"policy": {"kind": "single_agent", "joint_order": ["FL_hip"] + ["FR_hip_joint"] * 11}},
         r"policy.joint_order: expected joint names like 'FL_hip_joint'.*got \['FL_hip'\]"),
        ({"policy": {"kind": "single_agent", "joint_order": ["FL_hip_joint"]}},
         "policy.joint_order: expected a list of 12 values"),
        ({"action": {"scale": [0.25] * 5}}, "action.scale: expected one number or 12 values"),
        ({"action": {"kp": [20.0] * 4}}, "action.kp: expected one number, 3 values"),
        ({"action": {"default_pos": {"FL_hip_joint": 0.1}}}, "action.default_pos: expected one entry per leg"),
        ({"observation": [{"term": "dof_pos", "history": 0}]}, r"observation\[0\].history: expected a value >= 1"),
        ({"observation": [{"term": "dof_pos", "history_order": "latest"}]}, "history_order: expected one of"),
        ({"network": {"architecture": "mlp", "obs_dim": 35, "act_dim": 3, "hidden": [], "rnn_type": "rnn"}},
         "network.rnn_type: expected one of 'gru', 'lstm'"),
    ],
)
def test_new_fields_refuse_bad_values_in_one_line(data: dict, message: str) -> None:
    from masq_deploy.errors import ConfigError

    with pytest.raises(ConfigError, match=message) as info:
        PolicyContract.from_dict(data, "spec.toml")
    assert str(info.value).startswith("spec.toml: ") and "\n" not in str(info.value)


def test_history_widens_the_layout_and_old_contracts_stay_valid() -> None:
    c = PolicyContract.from_dict({"policy": {"kind": "single_agent"},
                                  "observation": [{"term": "dof_pos", "history": 5}, {"term": "projected_gravity"}]},
                                 "t")
    assert c.obs_dim == 63 and c.term_slices() == {"dof_pos": slice(0, 60), "projected_gravity": slice(60, 63)}
    old = PolicyContract().to_dict()
    for term in old["observation"]:
        for key in ("history", "history_order", "history_fill", "clip_first"):
            del term[key]
    del old["policy"]["joint_order"]
    assert PolicyContract.from_dict(old, "v1").to_dict() == PolicyContract().to_dict()
