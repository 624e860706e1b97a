"""The expert gait controller: its foot plan, its action form, and lockstep walks in the deployed loop on MuJoCo."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from masq_deploy.config import RobotConfig, load_robot_config
from masq_deploy.contract import ActionSection, PolicyContract
from masq_deploy.drivers.base import JointCommand
from masq_deploy.drivers.mujoco_sim.physics import Go2Sim
from masq_deploy.evaluation.lockstep import run_lockstep_scenario
from masq_deploy.evaluation.rig import DelayedSimDriver
from masq_deploy.evaluation.scenarios import Scenario, Trace, fell, score_scenario
from masq_deploy.runtime.gait import GaitClock
from masq_deploy.runtime.observation import ActionDecoder
from masq_deploy.training.dagger import DaggerAgent, run_episode
from masq_deploy.training.episodes import EpisodeSpec
from masq_deploy.training.gait_controller import GaitController, classify_gait
from masq_deploy.training.gait_controller_config import GaitControllerConfig
from masq_deploy.training.recipe import reference_contract

LEVEL = np.array([0.0, 0.0, -1.0])
ZERO3 = np.zeros(3)


@pytest.fixture(scope="module")
def robot() -> RobotConfig:
    return load_robot_config("go2")


@pytest.fixture(scope="module")
def contract() -> PolicyContract:
    return PolicyContract()


@pytest.fixture(scope="module")
def deployed(robot: RobotConfig) -> PolicyContract:
    """The contract the expert is deployed with: its own gains, the trained command ranges."""
    return reference_contract(robot)


class _Stand:
    """A policy that holds the default pose: every action zero."""

    def __init__(self, contract: PolicyContract) -> None:
        self.contract = contract

    def reset(self) -> None:
        pass

    def step(self, obs: np.ndarray) -> np.ndarray:
        return np.zeros((4, 3), np.float32)


def walk(robot: RobotConfig, contract: PolicyContract, scenario: Scenario,
         config: GaitControllerConfig | None = None) -> tuple[Trace, DaggerAgent]:
    """The expert in the policy slot of the lockstep rig for one scenario; its trace, and the agent with each
    policy step's observation and label."""
    agent = DaggerAgent(contract, GaitController(robot, contract, config))
    trace, _, _ = run_lockstep_scenario(agent, scenario, robot=robot)
    assert trace is not None
    return trace, agent


def plain_config(**changes: object) -> GaitControllerConfig:
    """A config whose targets are pure IK of the plan: no torque terms, no lead, no velocity feedback, no command
    rate limit."""
    base = dict(weight_ff=0.0, vel_ff=0.0, lead_steps=0.0, vel_gain=0.0, vel_int=0.0, yaw_gain=0.0, yaw_int=0.0,
                start_ramp_s=0.0, touchdown_blend=0.0, gait_overrides={}, cmd_accel=(1e9, 1e9, 1e9), att_kp=0.0,
                att_kd=0.0, yaw_torque_gain=0.0, swing_vel_ff=0.0, damping_ff=0.0, friction_ff=0.0)
    return GaitControllerConfig(**{**base, **changes})


def run_open_loop(ctl: GaitController, robot: RobotConfig, contract: PolicyContract,
                  command: tuple[float, float, float], steps: int, lin_vel: tuple[float, float, float] | None = None,
                  ang_vel: np.ndarray = ZERO3, gait: str = "trot") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step the controller with a level, unmoving observation; return per-step plans, stance masks and targets.

    The body's velocity is reported as the command (so there is no velocity error) unless lin_vel is given.
    """
    clock = GaitClock(contract, gait)
    spec = contract.gait.table[gait]
    q = np.asarray(robot.joints.default_pos, dtype=np.float64)
    v = np.array([command[0], command[1], 0.0]) if lin_vel is None else np.asarray(lin_vel, dtype=np.float64)
    plans, stances, targets = [], [], []
    leg_sdk = ctl.joints.leg_policy_to_sdk
    for _ in range(steps):
        phases = clock.phases()
        q_des = ctl.act(q, np.zeros(12), LEVEL, ang_vel, v, command, phases, spec.duration, spec.frequency)
        stance = np.empty(4, dtype=bool)
        stance[leg_sdk] = phases < spec.duration
        plans.append(ctl.foot_target.copy())
        stances.append(stance)
        targets.append(q_des.copy())
        clock.advance()
    return np.array(plans), np.array(stances), np.array(targets)


def test_stance_feet_move_backward_at_the_commanded_velocity(robot: RobotConfig, contract: PolicyContract) -> None:
    vx, vy = 0.4, -0.1
    ctl = GaitController(robot, contract, plain_config())
    plans, stances, _ = run_open_loop(ctl, robot, contract, (vx, vy, 0.0), steps=60)
    steps = 0
    for k in range(1, len(plans)):
        both = stances[k] & stances[k - 1]
        if not both.any():
            continue
        d = (plans[k] - plans[k - 1])[both]
        np.testing.assert_allclose(d[:, 0], -vx * ctl.dt, atol=1e-9)
        np.testing.assert_allclose(d[:, 1], -vy * ctl.dt, atol=1e-9)
        # A planted foot stays on the ground plane at the body height.
        np.testing.assert_allclose(plans[k][both, 2], ctl.nominal[0, 2], atol=1e-9)
        steps += int(both.sum())
    assert steps > 40


def test_stance_feet_sweep_tangentially_for_a_yaw_command(robot: RobotConfig, contract: PolicyContract) -> None:
    wz = 0.6
    ctl = GaitController(robot, contract, plain_config())
    plans, stances, _ = run_open_loop(ctl, robot, contract, (0.0, 0.0, wz), steps=30, ang_vel=np.array([0, 0, wz]))
    for k in range(1, len(plans)):
        both = stances[k] & stances[k - 1]
        p = plans[k - 1][both]
        # A ground-fixed point seen from a body turning at wz moves at -(w x p) = wz (y, -x).
        np.testing.assert_allclose((plans[k] - plans[k - 1])[both, :2], wz * ctl.dt * np.stack([p[:, 1], -p[:, 0]], 1),
                                   atol=1e-9)


def test_swing_rises_and_lands_at_the_raibert_target(robot: RobotConfig, contract: PolicyContract) -> None:
    cfg = plain_config()
    ctl = GaitController(robot, contract, cfg)
    vx = 0.5
    plans, stances, _ = run_open_loop(ctl, robot, contract, (vx, 0.0, 0.0), steps=75)
    spec = contract.gait.table["trot"]
    t_stance = spec.duration / spec.frequency
    ground = ctl.nominal[0, 2]
    # After the first cycle, each swing peaks near the swing height and lands where Raibert says.
    for leg in range(4):
        swing = ~stances[25:, leg]
        heights = plans[25:, leg, 2][swing] - ground
        assert heights.max() == pytest.approx(cfg.swing_height, abs=0.01)
        landings = [k for k in range(26, len(plans)) if stances[k, leg] and not stances[k - 1, leg]]
        assert landings
        for k in landings:
            # The last swing target (4 % of the swing before its end) is all but the landing point,
            # nominal + v T_stance / 2 when there is no velocity error, and nearly down on the ground.
            assert plans[k - 1, leg, 0] == pytest.approx(ctl.nominal[leg, 0] + vx * t_stance / 2, abs=0.01)
            assert plans[k - 1, leg, 2] == pytest.approx(ground, abs=0.1 * cfg.swing_height)


def test_raibert_moves_the_landing_forward_when_too_fast(robot: RobotConfig, contract: PolicyContract) -> None:
    def landing_x(measured_vx: float) -> float:
        ctl = GaitController(robot, contract, plain_config())
        plans, stances, _ = run_open_loop(ctl, robot, contract, (0.3, 0.0, 0.0), steps=60,
                                          lin_vel=(measured_vx, 0.0, 0.0))
        leg = 0
        k = next(k for k in range(26, 60) if stances[k, leg] and not stances[k - 1, leg])
        return float(plans[k - 1, leg, 0])

    assert landing_x(0.6) > landing_x(0.3) + 0.05
    assert landing_x(0.0) < landing_x(0.3) - 0.05


def test_targets_are_the_ik_of_the_plan_in_sdk_order(robot: RobotConfig, contract: PolicyContract) -> None:
    ctl = GaitController(robot, contract, plain_config())
    plans, _, targets = run_open_loop(ctl, robot, contract, (0.3, 0.1, 0.2), steps=20)
    # FK of the joint targets gives back the planned feet, leg by leg in SDK order: joint order and IK agree.
    np.testing.assert_allclose(ctl.kin.forward(targets), plans, atol=1e-6)
    # Right legs (SDK 0 and 2) sit at negative y, front legs (SDK 0 and 1) at positive x.
    assert (plans[:, [0, 2], 1] < 0).all() and (plans[:, [1, 3], 1] > 0).all()
    assert (plans[:, [0, 1], 0] > 0).all() and (plans[:, [2, 3], 0] < 0).all()


def test_weight_compensation_bends_the_targets_below_the_plan(robot: RobotConfig, contract: PolicyContract) -> None:
    stiff = GaitController(robot, contract, plain_config(weight_ff=1.0))
    plain = GaitController(robot, contract, plain_config())
    _, stances, with_ff = run_open_loop(stiff, robot, contract, (0.0, 0.0, 0.0), steps=20)
    _, _, without = run_open_loop(plain, robot, contract, (0.0, 0.0, 0.0), steps=20)
    mid = 6  # mid-stance of the first pair, where the weight share is full
    feet_ff = stiff.kin.forward(with_ff[mid])
    feet = plain.kin.forward(without[mid])
    loaded = stances[mid]
    # The PD law only pushes up on the ground if the target lies below it.
    assert (feet_ff[loaded, 2] < feet[loaded, 2] - 0.02).all()
    np.testing.assert_allclose(feet_ff[~loaded], feet[~loaded], atol=1e-9)


def test_action_form_inverts_the_contract_decoder(robot: RobotConfig, contract: PolicyContract) -> None:
    ctl = GaitController(robot, contract)
    _, _, targets = run_open_loop(ctl, robot, contract, (0.4, 0.0, 0.0), steps=10)
    decoder = ActionDecoder(contract, robot)
    for q_des in targets:
        a = ctl.to_action(q_des)
        assert a.shape == (4, 3)
        np.testing.assert_allclose(decoder.decode(a), q_des, atol=1e-12)
    np.testing.assert_allclose(ctl.to_action(ctl.default_pos), 0.0, atol=1e-12)
    # With walk-these-ways' hip_scale_reduction 0.5 a hip offset of 0.125 rad is a whole unit of action, and the
    # FL hip (SDK index 3) lands in row 0 (FL), column 0 (hip) of the policy layout.
    reduced = PolicyContract(action=ActionSection(hip_scale_reduction=0.5))
    ctl = GaitController(robot, reduced)
    q = ctl.default_pos.copy()
    q[3] += 0.125
    q[4] += 0.25
    a = ctl.to_action(q)
    expected = np.zeros((4, 3))
    expected[0, :2] = 1.0
    np.testing.assert_allclose(a, expected, atol=1e-12)


def test_classify_gait_names_every_gait_of_the_contract(contract: PolicyContract) -> None:
    for name in ("trot", "pace", "bound", "pronk"):
        clock = GaitClock(contract, name)
        for _ in range(7):
            assert classify_gait(clock.phases(), contract.policy.leg_order) == name
            clock.advance()
    assert classify_gait(np.array([0.0, 0.25, 0.5, 0.75]), contract.policy.leg_order) == "other"


def test_gait_overrides_reject_the_motor_gains() -> None:
    with pytest.raises(ValueError, match="kp"):
        GaitControllerConfig(gait_overrides={"trot": {"kp": 20.0}})


def test_lockstep_trot_walks_forward_without_falling(robot: RobotConfig, deployed: PolicyContract) -> None:
    scenario = Scenario(name="trot_3s", gait="trot", command=(0.5, 0.0, 0.0), duration_s=3.0,
                        metrics=("min_height", "max_tilt", "schedule"))
    trace, agent = walk(robot, deployed, scenario)
    forward = trace.base_pos[-1, 0] - trace.base_pos[0, 0]
    assert forward >= 1.0
    assert not fell(trace)
    rows = {r.metric: r for r in score_scenario(trace, scenario)}
    assert rows["schedule"].passed, rows["schedule"]
    # The expert labelled every policy step from the loop's own inputs, and the estimate it walked on tracked
    # the truth.
    assert len(agent.labels) == 150 and agent.obs[0].shape == (4, 35)
    walking = trace.time > 1.0
    assert np.abs(trace.est_lin_vel[walking, 0] - trace.true_lin_vel[walking, 0]).mean() < 0.05


def test_standing_still_scores_no_drift_and_a_failed_walk(robot: RobotConfig, deployed: PolicyContract) -> None:
    scenario = Scenario(name="stand", gait="trot", command=(0.5, 0.0, 0.0), duration_s=1.0,
                        metrics=("drift", "forward_4m", "max_tilt"))
    trace, _, _ = run_lockstep_scenario(_Stand(deployed), scenario, robot=robot)
    rows = {r.metric: r for r in score_scenario(trace, scenario)}
    assert rows["drift"].passed and rows["max_tilt"].passed
    assert not rows["forward_4m"].passed
    with pytest.raises(ValueError, match="unknown metric"):
        score_scenario(trace, dataclasses.replace(scenario, metrics=("nope",)))


#: The expert's hardest envelope points (gait, command, largest tilt allowed in rad), a few seconds each in
#: lockstep: the ones it fell at before the attitude forces, the yaw torque and the command rate limit.
_ENVELOPE = [
    ("trot", (0.0, -0.3, 0.0), 0.4),
    ("trot", (0.0, 0.0, 1.0), 0.4),
    ("trot", (0.0, 0.0, -1.0), 0.4),
    ("trot", (0.8, 0.0, 0.0), 0.4),
    ("pronk", (0.3, 0.0, 0.0), 0.4),
    ("bound", (0.3, 0.0, 0.0), 0.4),
]


@pytest.mark.parametrize(("gait", "command", "max_tilt"), _ENVELOPE, ids=[f"{g}-{c}" for g, c, _ in _ENVELOPE])
def test_lockstep_expert_envelope(robot: RobotConfig, deployed: PolicyContract, gait: str,
                                  command: tuple[float, float, float], max_tilt: float) -> None:
    scenario = Scenario(name=f"{gait}_{command}", gait=gait, command=command, duration_s=4.0)
    trace, _ = walk(robot, deployed, scenario)
    assert not fell(trace)
    assert float(np.abs(trace.rpy[:, :2]).max()) < max_tilt
    if command[2]:
        # The turn is carried, not just survived: at least 70 % of the commanded heading change (ramp included).
        turned = trace.rpy[-1, 2] - trace.rpy[0, 2]
        assert turned / (command[2] * scenario.duration_s) > 0.7


def _unbounded() -> GaitControllerConfig:
    """The expert without its trot's stance bound."""
    overrides = dict(GaitControllerConfig().gait_overrides)
    overrides["trot"] = {k: v for k, v in overrides["trot"].items() if not k.startswith("stance_lead")}
    return GaitControllerConfig(gait_overrides=overrides)


def test_a_scenarios_latency_puts_the_motors_behind(robot: RobotConfig) -> None:
    # trot_0.8_lag's 3 ticks (6 ms): each tick the motors take up the command sent 3 ticks before, and until the
    # first of them arrives they hold the one they had.
    sim = Go2Sim(robot)
    sim.reset("standing")
    applied: list[float] = []
    set_command = sim.set_command
    sim.set_command = lambda q, *rest: (applied.append(float(q[0])), set_command(q, *rest))
    driver = DelayedSimDriver(robot, sim, clock=lambda: sim.time, delay_ticks=3)
    driver.configure()
    driver.activate()
    held = len(applied)
    default = np.asarray(robot.joints.default_pos, dtype=np.float64)
    for k in range(6):
        driver.write(JointCommand(q=default + 0.01 * k, kp=np.full(12, 20.0), kd=np.full(12, 0.5)))
    driver.shutdown()
    sent = [float(default[0]) + 0.01 * k for k in range(3)]
    assert len(set(applied[held:held + 3])) == 1 and applied[held:held + 3] != sent[:1] * 3
    np.testing.assert_allclose(applied[held + 3:held + 6], sent)


def test_a_stance_bound_from_a_speed_on_carries_the_fast_trot_through_latency(
        robot: RobotConfig, deployed: PolicyContract) -> None:
    gated = GaitControllerConfig()  # the trot's override: bounded at 0.06 m from 0.5 m/s on
    assert gated.gait_overrides["trot"] == {"stance_lead_max": 0.06, "stance_lead_min_vx": 0.5}
    late = Scenario(name="trot_0.8_lag", gait="trot", command=(0.8, 0.0, 0.0), duration_s=5.0, delay_ticks=3)
    assert not fell(walk(robot, deployed, late, gated)[0])
    # Without the bound the plan runs out past the legs' reach and the trot falls (on the deployed loop, within
    # 3 s, on time as well).
    assert fell(walk(robot, deployed, late, _unbounded())[0])
    # Below the speed the plan is the unbounded one, step for step.
    slow = Scenario(name="trot_0.3", gait="trot", command=(0.3, 0.0, 0.0), duration_s=2.0)
    runs = [np.stack(walk(robot, deployed, slow, cfg)[1].labels) for cfg in (gated, _unbounded())]
    assert np.array_equal(runs[0], runs[1])


def test_a_stance_plan_held_near_the_measured_foot_walks_one_metre_per_second(
        robot: RobotConfig, deployed: PolicyContract) -> None:
    scenario = Scenario(name="trot_1.0", gait="trot", command=(1.0, 0.0, 0.0), duration_s=10.0)
    capped, _ = walk(robot, deployed, scenario, GaitControllerConfig(stance_lead_max=0.06))
    assert not fell(capped) and float(np.abs(capped.rpy[:, :2]).max()) < 0.4
    speed = (capped.base_pos[-1, 0] - capped.base_pos[0, 0]) / scenario.duration_s
    assert speed > 0.8, f"{speed:.2f} m/s for 1.0 commanded"


def test_command_is_rate_limited_from_rest(robot: RobotConfig, contract: PolicyContract) -> None:
    ctl = GaitController(robot, contract)
    run_open_loop(ctl, robot, contract, (0.5, 0.0, 1.0), steps=1)
    ax, _, aw = ctl.config.cmd_accel
    np.testing.assert_allclose(ctl._cmd, [ax * ctl.dt, 0.0, aw * ctl.dt])
    run_open_loop(ctl, robot, contract, (0.5, 0.0, 1.0), steps=99)
    np.testing.assert_allclose(ctl._cmd, [0.5, 0.0, 1.0])


def test_stance_forces_carry_the_weight_and_push_level() -> None:
    feet = np.array([[0.19, -0.14, -0.28], [0.19, 0.14, -0.28], [-0.19, -0.14, -0.28], [-0.19, 0.14, -0.28]])
    share = np.full(4, 0.25)
    f = GaitController._stance_forces(feet, share, 150.0, -10.0, 0.0, 0.0)
    assert f.sum() == pytest.approx(150.0)
    # Negative torque about x (the left side up): more force on the right feet (SDK rows 0 and 2).
    assert (feet[:, 1] * f).sum() == pytest.approx(-10.0)
    assert f[0] > f[1] and f[2] > f[3]
    # A diagonal pair cannot push about its own line: only the torque's part across it is made.
    diag = np.array([1.0, 0.0, 0.0, 1.0]) * 0.5
    f = GaitController._stance_forces(feet, diag, 150.0, -10.0, 0.0, 0.0)
    assert f[1] == 0.0 and f[2] == 0.0 and f.sum() == pytest.approx(150.0)


def test_the_bound_follows_a_forward_command_slowly_enough_to_start_from_lying(robot: RobotConfig) -> None:
    # From lying, STAND leaves the feet narrower than the default pose. Following a step to 0.3 m/s at the
    # trot's 1.5 m/s^2, the bound's first strides threw it over within 2 s; at its own 0.5 m/s^2 it walks on.
    default = GaitControllerConfig()
    assert default.gait_overrides["bound"]["cmd_accel"] == (0.5, 1.0, 2.0) and default.cmd_accel == (1.5, 1.0, 2.0)
    brisk = dataclasses.replace(default, gait_overrides={**default.gait_overrides, "bound": {
        **default.gait_overrides["bound"], "cmd_accel": default.cmd_accel}})
    contract = reference_contract(robot)
    spec = EpisodeSpec(seed=0, gait="bound", duration_s=4.0, commands=[(0.0, (0.3, 0.0, 0.0))], pushes=[],
                       start_pose="lying")
    walked = {}
    for name, cfg in (("default", default), ("brisk", brisk)):
        ep = run_episode(spec, robot, contract, expert_factory=lambda r, c, cfg=cfg: GaitController(r, c, cfg))
        walked[name] = ep.fell, ep.steps
    assert walked["default"] == (False, 200) and walked["brisk"][0], walked


def test_known_dynamics_are_read_from_the_simulated_robot(robot: RobotConfig, contract: PolicyContract) -> None:
    from types import SimpleNamespace

    from masq_deploy.drivers.mujoco_sim.dynamics import SimDynamics
    from masq_deploy.drivers.mujoco_sim.physics import Go2Sim
    from masq_deploy.training.gait_controller_config import KnownDynamics

    nominal = KnownDynamics.from_sim(Go2Sim(robot))
    assert nominal.joint_damping == KnownDynamics().joint_damping
    assert nominal.frictionloss == KnownDynamics().frictionloss
    assert nominal.mass == pytest.approx(15.2, abs=0.05)
    sim = Go2Sim(robot, dynamics=SimDynamics(joint_damping=2.0, frictionloss=0.6, motor_strength=0.85, payload_kg=2.0))
    # The plain controller (the bundled policy's teacher) never reads them: it plans with the model's.
    plain = GaitController(robot, contract)
    plain.bind(SimpleNamespace(driver=SimpleNamespace(sim=sim)))
    assert plain.dynamics == KnownDynamics()
    ctl = GaitController(robot, contract, GaitControllerConfig.privileged_teacher())
    ctl.bind(SimpleNamespace(driver=SimpleNamespace(sim=sim)))
    known = ctl.dynamics
    assert known.joint_damping == (2.0,) * 12 and known.frictionloss == pytest.approx((0.6,) * 12)
    assert known.motor_strength == 0.85 and known.mass == pytest.approx(nominal.mass + 2.0)
    np.testing.assert_allclose(ctl.kp_true, 0.85 * ctl.kp)
    # A loop with no simulated robot under it leaves the bundled model's.
    ctl.bind(SimpleNamespace(driver=object()))
    assert ctl.dynamics == KnownDynamics()


def test_passive_damping_is_folded_into_the_swing_targets(robot: RobotConfig, contract: PolicyContract) -> None:
    from masq_deploy.training.gait_controller_config import KnownDynamics

    def targets(damping: float) -> np.ndarray:
        known = KnownDynamics(joint_damping=(damping,) * 12, frictionloss=(0.0,) * 12)
        ctl = GaitController(robot, contract, plain_config(damping_ff=1.0), dynamics=known)
        return run_open_loop(ctl, robot, contract, (0.3, 0.0, 0.0), steps=40)[2]

    plain, damped = targets(0.0), targets(2.0)
    # The damped robot's targets lead the plan by b dq_ref / kp: up to about 0.4 rad in a fast swing.
    diff = np.abs(damped - plain)
    assert 0.01 < diff.max() < 0.6


def test_passive_compensation_fades_out_over_the_forward_speeds_given(robot: RobotConfig,
                                                                       contract: PolicyContract) -> None:
    from masq_deploy.training.gait_controller_config import KnownDynamics

    known = KnownDynamics(joint_damping=(2.0,) * 12, frictionloss=(0.5,) * 12)

    def lead(vx: float, fade: tuple[float, float]) -> float:
        """How far the damped robot's targets lead the undamped one's, at a steady forward command."""
        out = []
        for dyn in (known, KnownDynamics(joint_damping=(0.0,) * 12, frictionloss=(0.0,) * 12)):
            cfg = plain_config(damping_ff=1.0, friction_ff=1.0, passive_fade_vx=fade)
            out.append(run_open_loop(GaitController(robot, contract, cfg, dynamics=dyn), robot, contract,
                                     (vx, 0.0, 0.0), steps=40)[2])
        return float(np.abs(out[0] - out[1]).max())

    fade = (0.5, 1.0)
    assert lead(0.4, fade) == pytest.approx(lead(0.4, (0.0, 0.0)))
    assert lead(1.0, fade) == 0.0 and lead(1.2, fade) == 0.0 and lead(1.0, (0.0, 0.0)) > 0.01
    # Half way through the fade, half of it: the term is linear in its share.
    assert lead(0.75, fade) == pytest.approx(0.5 * lead(0.75, (0.0, 0.0)), rel=1e-6)
    assert GaitControllerConfig.privileged_teacher().gait_overrides["trot"]["passive_fade_vx"] == fade


def test_the_faded_terms_come_back_where_a_damped_robot_walks_short(robot: RobotConfig,
                                                                     contract: PolicyContract) -> None:
    from masq_deploy.training.gait_controller_config import KnownDynamics

    def lead(damping: float, walks: float, fade: tuple[float, float] = (0.5, 1.0)) -> float:
        """How far the damped robot's targets lead the undamped one's, commanded 1 m/s and walking ``walks``, over
        the last second of 5 (the lagged command has settled)."""
        out = []
        for dyn in (KnownDynamics(joint_damping=(damping,) * 12, frictionloss=(0.5,) * 12),
                    KnownDynamics(joint_damping=(0.0,) * 12, frictionloss=(0.0,) * 12)):
            cfg = plain_config(damping_ff=1.0, friction_ff=1.0, passive_fade_vx=fade, passive_short_vx=(0.15, 0.4),
                               passive_short_damping=(0.8, 1.5))
            out.append(run_open_loop(GaitController(robot, contract, cfg, dynamics=dyn), robot, contract,
                                     (1.0, 0.0, 0.0), steps=250, lin_vel=(walks, 0.0, 0.0))[2][-50:])
        return float(np.abs(out[0] - out[1]).max())

    # Walking at its command, or 0.1 m/s short of it, a robot gets none of the faded terms, however damped.
    assert lead(2.0, 1.0) == 0.0 and lead(2.0, 0.9) == 0.0
    # 0.7 m/s short on joints damped 2 N m s/rad: all of them, as if they never faded.
    assert lead(2.0, 0.3) == pytest.approx(lead(2.0, 0.3, fade=(0.0, 0.0)), rel=1e-9) and lead(2.0, 0.3) > 0.01
    # As short on joints damped 0.5: none (slow for some other reason); on joints damped 1.15, half.
    assert lead(0.5, 0.3) == 0.0
    assert lead(1.15, 0.3) == pytest.approx(0.5 * lead(1.15, 0.3, fade=(0.0, 0.0)), rel=1e-6)
    trot = GaitControllerConfig.privileged_teacher().gait_overrides["trot"]
    assert (trot["passive_short_vx"], trot["passive_short_damping"]) == ((0.15, 0.4), (0.8, 1.5))
    assert GaitControllerConfig().passive_short_vx == (0.0, 0.0)


def test_the_privileged_teacher_trots_one_metre_per_second_on_damped_joints(robot: RobotConfig) -> None:
    from masq_deploy.evaluation.dynamics_ranges import HELD_OUT
    from masq_deploy.evaluation.randomization import RigDraw
    from masq_deploy.evaluation.scenarios import SCENARIOS

    deployed = reference_contract(robot)
    fast = next(sc for sc in SCENARIOS if sc.name == "trot_1.0")
    teacher = GaitControllerConfig.privileged_teacher()
    faded = dataclasses.replace(teacher, gait_overrides={
        **teacher.gait_overrides, "trot": {**teacher.gait_overrides["trot"], "passive_short_vx": (0.0, 0.0)}})
    tracking = {}
    for name, cfg in (("teacher", teacher), ("faded", faded)):
        agent = DaggerAgent(deployed, GaitController(robot, deployed, cfg))
        trace = run_lockstep_scenario(agent, fast, robot=robot, draw=RigDraw(dynamics=HELD_OUT["soft_joints"]))[0]
        assert trace is not None and not fell(trace)
        tracking[name] = next(r for r in score_scenario(trace, fast) if r.metric == "tracking")
    # The held-out soft_joints robot: 5 m in 10 s is the row's bar; with its terms faded out the teacher walked 3.5.
    assert tracking["teacher"].passed and not tracking["faded"].passed, tracking


def test_weak_drivers_get_their_damping_made_up_about_the_plan(robot: RobotConfig, contract: PolicyContract) -> None:
    from masq_deploy.training.gait_controller_config import KnownDynamics

    def lead(kd_scale: float, restore: float) -> float:
        """How far the targets with the damping made up lead those without it, open loop (dq = 0)."""
        out = []
        for c in (restore, 0.0):
            ctl = GaitController(robot, contract, plain_config(kd_restore=c), dynamics=KnownDynamics(kd_scale=kd_scale))
            out.append(run_open_loop(ctl, robot, contract, (0.3, 0.0, 0.0), steps=40)[2])
        return float(np.abs(out[0] - out[1]).max())

    assert lead(0.5, 1.6) > 0.005
    assert lead(2.0, 1.6) == 0.0  # drivers damping more than asked: nothing is added
    assert lead(0.5, 1.6) == pytest.approx(2.0 * lead(0.5, 1.05), rel=1e-6)  # in proportion to what is missing
    # About the plan: a joint moving faster than planned is held back by exactly the missing damping.
    known, cfg, spec = KnownDynamics(kd_scale=0.5), plain_config(kd_restore=1.6), contract.gait.table["trot"]
    q, v = np.asarray(robot.joints.default_pos, dtype=np.float64), np.array([0.3, 0.0, 0.0])
    phases = GaitClock(contract, "trot").phases()
    targets = []
    for dq in (np.zeros(12), np.full(12, 0.5)):
        ctl = GaitController(robot, contract, cfg, dynamics=known)
        targets.append(ctl.act(q, dq, LEVEL, ZERO3, v, (0.3, 0.0, 0.0), phases, spec.duration, spec.frequency).copy())
    np.testing.assert_allclose(targets[1] - targets[0], -(1.6 * ctl.kd - ctl.kd_true) * 0.5 / ctl.kp_true, atol=1e-12)
    teacher = GaitControllerConfig.privileged_teacher()
    assert GaitControllerConfig().kd_restore == 0.0 and teacher.kd_restore == 1.6
    assert teacher.gait_overrides["trot"]["kd_restore"] == 1.0  # the trot: only what weak drivers leave out


def test_the_privileged_teacher_walks_where_the_plain_one_falls_and_leaves_the_plain_one_as_it_was(
        robot: RobotConfig) -> None:
    from masq_deploy.drivers.mujoco_sim.dynamics import SimDynamics
    from masq_deploy.evaluation.randomization import RigDraw
    from masq_deploy.evaluation.scenarios import SCENARIOS

    deployed = reference_contract(robot)
    bound = next(sc for sc in SCENARIOS if sc.name == "bound_0.3")
    damped = RigDraw(dynamics=SimDynamics(joint_damping=2.0))
    runs = {}
    for name, cfg in (("plain", GaitControllerConfig()), ("privileged", GaitControllerConfig.privileged_teacher())):
        agent = DaggerAgent(deployed, GaitController(robot, deployed, cfg))
        runs[name] = run_lockstep_scenario(agent, bound, robot=robot, draw=damped)[0]
    assert fell(runs["plain"]) and not fell(runs["privileged"])
    assert GaitControllerConfig().privileged is False and GaitControllerConfig().damping_ff == 0.0


def test_the_privileged_teacher_fits_the_ground_under_its_stance_feet(robot: RobotConfig,
                                                                      contract: PolicyContract) -> None:
    cfg = GaitControllerConfig.privileged_teacher()
    ctl = GaitController(robot, contract, cfg)
    ctl.reset()
    # Four stance feet on a plane rising 0.1 forward and falling 0.05 to the left, in the level frame.
    feet = np.array([[0.19, -0.13, 0.0], [0.19, 0.13, 0.0], [-0.19, -0.13, 0.0], [-0.19, 0.13, 0.0]])
    feet[:, 2] = -0.27 + 0.1 * feet[:, 0] - 0.05 * feet[:, 1]
    for _ in range(400):
        grad = ctl._follow_ground(feet, np.ones(4, dtype=bool), cfg)
    np.testing.assert_allclose(grad, [0.1, -0.05], atol=1e-4)
    # A steeper ground is followed only to the bound; the plain controller follows none.
    feet[:, 2] = -0.27 + 0.6 * feet[:, 0]
    for _ in range(400):
        grad = ctl._follow_ground(feet, np.ones(4, dtype=bool), cfg)
    assert grad[0] == pytest.approx(cfg.ground_grade_max, abs=1e-3)
    assert GaitControllerConfig().ground_follow == 0.0
