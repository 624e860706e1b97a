"""Cost of one policy step's compute: ObservationBuilder.build + OnnxPolicy.step + ActionDecoder.decode.

The bundled default policy (``masq_deploy/assets/policies/default.onnx``) on random robot states. The baseline is
the same step with the observation built term by term and the actions decoded the plain way (below, as the runtime
did before its builder was compiled into index tables); both run the same ONNX graph through their own
:class:`~masq_deploy.runtime.onnx_policy.OnnxPolicy`, in alternating blocks, and must give the same observations
and joint targets bit for bit.

``--pause-us`` waits (busy) that long before each step. The control loop steps the policy once every ten ticks, after
other work (and, on a shared machine, other processes) has had the caches: a step there costs several times its
back-to-back cost, most of it in onnxruntime.

    python benchmarks/policy_step_cost.py [--steps 5000] [--rounds 10] [--pause-us 0]

The last line printed is the headline: ``policy_step_us <ours> us ratio <baseline / ours>`` (medians).
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np

from masq_deploy.config import RobotConfig, load_robot_config
from masq_deploy.contract import PolicyContract
from masq_deploy.joints import JointMap
from masq_deploy.runtime.observation import ActionDecoder, ObservationBuilder, ObsInputs
from masq_deploy.runtime.onnx_policy import OnnxPolicy
from masq_deploy.runtime.preflight import DEFAULT_POLICY


class TermByTerm:
    """The observation built one term at a time: fill, clip, scale, clip; history rings; global clip; cast."""

    def __init__(self, c: PolicyContract, robot: RobotConfig) -> None:
        self.c, self.p2s = c, JointMap.build(robot, c).policy_to_sdk
        self.default = np.array(c.default_pose())
        self.cmd_scales = np.array(c.commands.scales)
        self.ids = np.array(c.policy.agent_ids).reshape(4, 1)
        self.obs = np.zeros((c.num_agents, c.obs_dim), np.float32)
        self.rings: dict[str, list[np.ndarray]] = {}

    def reset(self) -> None:
        self.rings.clear()

    def _raw(self, name: str, size: int, x: ObsInputs) -> np.ndarray:
        shape = (self.c.num_agents, size)
        if name in ("dof_pos", "dof_vel"):
            v = x.q[self.p2s] - self.default if name == "dof_pos" else x.dq[self.p2s]
            return v.reshape(shape)
        if name == "commands":
            return np.broadcast_to(x.commands[:size] * self.cmd_scales[:size], shape).copy()
        if name == "agent_id":
            return self.ids.copy()
        if name in ("last_action", "last_last_action", "director"):
            return getattr(x, name).reshape(shape).astype(np.float64)
        return np.broadcast_to(getattr(x, name), shape).astype(np.float64)

    def build(self, x: ObsInputs) -> np.ndarray:
        parts = []
        for t in self.c.observation:
            assert t.size is not None
            v = self._raw(t.term, t.size, x)
            if t.clip and t.clip_first:
                v = np.clip(v, -t.clip, t.clip)
            v = v * np.array(t.scales())
            if t.clip and not t.clip_first:
                v = np.clip(v, -t.clip, t.clip)
            if t.history > 1:
                ring = self.rings.get(t.term)
                if ring is None:
                    fill = v if t.history_fill == "first" else np.zeros_like(v)
                    ring = self.rings[t.term] = [fill] * (t.history - 1)
                ring.append(v)
                del ring[0]
                v = np.concatenate(ring if t.history_order == "oldest_first" else ring[::-1], axis=1)
            parts.append(v)
        obs = np.concatenate(parts, axis=1)
        if self.c.obs_clip:
            obs = np.clip(obs, -self.c.obs_clip, self.c.obs_clip)
        self.obs[:] = obs
        return self.obs


class PlainDecoder:
    """Actions -> joint targets: clip, scale, add the default pose, reorder to SDK order."""

    def __init__(self, c: PolicyContract, robot: RobotConfig) -> None:
        self.p2s = JointMap.build(robot, c).policy_to_sdk
        self.default = np.array(c.default_pose())
        self.scale = np.array(c.joint_values("scale"))
        self.clip = c.action.clip
        self.q_des = np.zeros(12)

    def decode(self, actions: np.ndarray) -> np.ndarray:
        if self.clip:
            np.clip(actions, -self.clip, self.clip, out=actions)
        self.q_des[self.p2s] = actions.reshape(12).astype(np.float64) * self.scale + self.default
        return self.q_des


def main() -> None:
    """Time both variants, check they agree, print medians, headline last."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5000, help="timed steps per variant")
    parser.add_argument("--warmup", type=int, default=300)
    parser.add_argument("--rounds", type=int, default=10, help="alternating blocks per variant")
    parser.add_argument("--pause-us", type=float, default=0.0, help="busy wait before each step (us)")
    args = parser.parse_args()

    robot = load_robot_config("go2")
    variants = {}
    for name, builder, decoder in (("ours", ObservationBuilder, ActionDecoder), ("baseline", TermByTerm, PlainDecoder)):
        policy = OnnxPolicy.load(DEFAULT_POLICY)
        c = policy.contract
        variants[name] = (builder(c, robot), policy, decoder(c, robot), ObsInputs.zeros(c))
    c = variants["ours"][1].contract
    rng = np.random.default_rng(0)
    pool = 64
    states = {"q": np.array(c.default_pose())[None] + 0.2 * rng.standard_normal((pool, 12)),
              "dq": 3.0 * rng.standard_normal((pool, 12)),
              "projected_gravity": 0.1 * rng.standard_normal((pool, 3)) + [0.0, 0.0, -1.0],
              "base_ang_vel": 0.5 * rng.standard_normal((pool, 3)),
              "base_lin_vel": 0.3 * rng.standard_normal((pool, 3)),
              "director": rng.uniform(-1.0, 1.0, (pool, 4))}
    clock = time.perf_counter_ns
    pause_ns = int(args.pause_us * 1e3)
    times = {name: {part: [] for part in ("build", "step", "decode", "total")} for name in variants}
    last = {}

    def one(name: str, i: int, record: bool) -> None:
        builder, policy, decoder, x = variants[name]
        for key, values in states.items():
            getattr(x, key)[:] = values[i % pool]
        if pause_ns:
            end = clock() + pause_ns
            while clock() < end:
                pass
        t0 = clock()
        obs = builder.build(x)
        t1 = clock()
        actions = policy.step(obs)
        t2 = clock()
        q_des = decoder.decode(actions)
        t3 = clock()
        x.last_last_action[:] = x.last_action
        x.last_action[:] = actions
        last[name] = (obs.tobytes(), q_des.tobytes())
        if record:
            for part, dt in zip(("build", "step", "decode", "total"), (t1 - t0, t2 - t1, t3 - t2, t3 - t0),
                                strict=True):
                times[name][part].append(dt / 1e3)

    def both(i: int, record: bool) -> None:
        for name in variants:
            one(name, i, record)
        if last["ours"] != last["baseline"]:
            raise SystemExit(f"step {i}: the two variants disagree")

    for i in range(args.warmup):
        both(i, False)
    per_round = max(1, args.steps // args.rounds)
    for r in range(args.rounds):
        for name in variants:  # blocks of steps, alternating, so background load hits both alike
            for j in range(per_round):
                one(name, args.warmup + r * per_round + j, True)
        both(args.warmup + (r + 1) * per_round, False)  # the two still agree (same inputs, same history)

    print(f"machine  {platform.machine()} {platform.processor() or ''}, python {platform.python_version()}")
    print(f"policy   {DEFAULT_POLICY.name}: obs [{c.num_agents}, {c.obs_dim}] -> actions [{c.num_agents}, "
          f"{c.act_dim}], {per_round * args.rounds} steps per variant, pause {args.pause_us:g} us before each")
    med = {name: {part: float(np.median(v)) for part, v in parts.items()} for name, parts in times.items()}
    for name in variants:
        m = med[name]
        print(f"{name:9s} build {m['build']:7.1f} us  step {m['step']:7.1f} us  decode {m['decode']:6.1f} us  "
              f"total {m['total']:7.1f} us  (p99 {np.percentile(times[name]['total'], 99):.1f} us)")
    ours, base = med["ours"]["total"], med["baseline"]["total"]
    print(f"policy_step_us {ours:.1f} us ratio {base / ours:.2f}")


if __name__ == "__main__":
    main()
