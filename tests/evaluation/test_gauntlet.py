"""The gauntlet: robots drawn from the dynamics ranges, cases run on a pool, a summary a user can act on."""

from __future__ import annotations

import dataclasses
import json
import math
import re

import numpy as np
import pytest

from masq_deploy.cli import EXIT_ERROR, EXIT_USAGE, main
from masq_deploy.drivers.mujoco_sim.dynamics import SimDynamics
from masq_deploy.errors import ConfigError
from masq_deploy.evaluation.dynamics_ranges import HELD_OUT, PARAMS, draw_dynamics, ranges_table
from masq_deploy.evaluation.gauntlet import (
    GAUNTLET_SCENARIOS,
    Case,
    CaseResult,
    Gauntlet,
    build_cases,
    draw_robot,
    load_draw,
    open_pool,
    run_gauntlet,
)
from masq_deploy.evaluation.gauntlet_report import shipping_misses, summary, telling_splits
from masq_deploy.evaluation.randomization import RigDraw
from masq_deploy.evaluation.scenarios import Row
from masq_deploy.runtime.session import DEFAULT_POLICY


def test_draws_are_the_seed_and_index_alone_and_stay_in_their_set() -> None:
    assert draw_robot(3, 7, "wide") == draw_robot(3, 7, "wide")
    assert draw_robot(3, 7, "wide") != draw_robot(3, 8, "wide")
    wide = [draw_dynamics(np.random.default_rng([0, k]), "wide") for k in range(200)]
    nominal = [draw_dynamics(np.random.default_rng([0, k]), "nominal") for k in range(50)]
    for p in PARAMS:
        values = np.array([getattr(d, p.name) for d in wide])
        assert values.min() >= p.wide[0] and values.max() <= p.wide[1], p.name
        values = np.array([getattr(d, p.name) for d in nominal])
        assert values.min() >= p.nominal[0] and values.max() <= p.nominal[1], p.name
    # Damping is log-uniform: as many draws below the sources' geometric middle as above it.
    damping = np.array([d.joint_damping for d in wide])
    assert 0.35 < np.mean(damping < math.sqrt(0.05 * 2.0)) < 0.65
    grounds = {("slope" if d.slope_deg else "rough" if d.rough_m else "steps" if d.step_m else "level") for d in wide}
    assert grounds == {"level", "slope", "rough", "steps"}
    assert all(d.flat and d.slope_deg == 0.0 for d in nominal)
    # No drawn robot is a held-out one: each of those lies outside the wide set somewhere.
    for name, dyn in HELD_OUT.items():
        outside = [p.name for p in PARAMS if getattr(dyn, p.name) is not None
                   and not p.wide[0] <= getattr(dyn, p.name) <= p.wide[1]]
        assert outside, name
    assert ranges_table().count("\n") == len(PARAMS) + 2


def test_every_scenario_and_policy_meets_the_same_robots() -> None:
    a = build_cases("a.onnx", ["trot_0.5", "bound_0.3"], robots=4, seed=2)
    b = build_cases("b.onnx", ["pace_0.3"], robots=4, seed=2)
    per = len(HELD_OUT) + 4
    assert len(a) == 2 * per and len(b) == per
    drawn = lambda cases, s: [c.draw for c in cases if c.scenario == s and c.index >= 0]  # noqa: E731
    assert drawn(a, "trot_0.5") == drawn(a, "bound_0.3") == drawn(b, "pace_0.3")
    assert [c.robot for c in a if c.index < 0][:len(HELD_OUT)] == list(HELD_OUT)
    for bad, match in (({"scenarios": ["nope"]}, "--scenario: unknown nope"), ({"which": "huge"}, "--set: unknown"),
                       ({"robots": 0}, "--robots: expected at least 1")):
        kwargs = {"scenarios": ["trot_0.5"], "robots": 2, **bad}
        with pytest.raises(ConfigError, match=match):
            build_cases("a.onnx", kwargs.pop("scenarios"), **kwargs)


def _result(scenario: str, damping: float, passed: bool, index: int = 0) -> CaseResult:
    case = Case(policy="p", robot_config="go2", heading_hold=None, scenario=scenario, robot=f"draw {index}",
                index=index, draw=RigDraw(dynamics=SimDynamics(joint_damping=damping, payload_kg=0.1 * index)),
                seed=index)
    row = Row(scenario=scenario, metric="max_tilt", value=0.1 if passed else 3.1, target="< 0.6", passed=passed)
    return CaseResult(case=case, rows=[row], fell_at_s=None if passed else 1.0, max_tilt=row.value, wall_s=1.0)


def test_the_telling_split_finds_the_parameter_the_failures_follow() -> None:
    rs = [_result("bound_0.3", d, d <= 1.0, i) for i, d in enumerate(np.linspace(0.1, 2.0, 20))]
    best = telling_splits(rs, top=2)
    assert best[0].param == "joint_damping" and best[0].above
    assert 1.0 < best[0].threshold < 1.1
    assert (best[0].fail_side, best[0].fail_other) == (10, 0)
    assert re.search(r"bound_0.3 fails in 10 of 10 robots with joint_damping > 1\.\d+, 0 of 10", best[0].describe(
        "bound_0.3"))
    assert telling_splits([_result("x", d, True, i) for i, d in enumerate((0.1, 0.2))]) == []


def _walked(scenario: str, robot: str, *, fell: bool = False, far: bool = True) -> CaseResult:
    case = Case(policy="p", robot_config="go2", heading_hold=None, scenario=scenario, robot=robot,
                index=-1 if robot in HELD_OUT else 0, draw=RigDraw(), seed=0)
    rows = [Row(scenario=scenario, metric="max_tilt", value=3.1 if fell else 0.1, target="< 0.6", passed=not fell)]
    if scenario == "trot_0.5":
        rows.append(Row(scenario=scenario, metric="forward_4m", value=4.2 if far else 3.5, target=">= 4.0 m",
                        passed=far))
    return CaseResult(case=case, rows=rows, fell_at_s=1.0 if fell else None, max_tilt=rows[0].value, wall_s=1.0)


def test_the_shipping_bar_asks_no_falls_the_trots_distance_and_whole_held_out_tables() -> None:
    draws = [_walked(s, f"draw {i}") for s in GAUNTLET_SCENARIOS for i in range(10)]
    held = [_walked(s, robot) for robot in HELD_OUT for s in ("zero", "pace_0.3")]
    assert shipping_misses(draws, held) == []
    # One fall in ten is within the bar, two are not; a short trot counts against the distance, not the falls.
    one_fall = [_walked("pace_0.3", "draw 0", fell=True) if r.case.scenario == "pace_0.3" and r.case.robot == "draw 0"
                else r for r in draws]
    assert shipping_misses(one_fall, held) == []
    two = [_walked("pace_0.3", r.case.robot, fell=True) if r.case.scenario == "pace_0.3" and r.case.robot in
           ("draw 0", "draw 1") else r for r in draws]
    short = [_walked("trot_0.5", r.case.robot, far=False) if r.case.scenario == "trot_0.5" and r.case.robot in
             ("draw 0", "draw 1") else r for r in draws]
    assert shipping_misses(two, held) == ["pace_0.3: walks without a fall on 8/10 draws, below 90%"]
    assert shipping_misses(short, held) == ["trot_0.5: covers 4.0 m in 10 s on 8/10 draws, below 90%"]
    robot = next(iter(HELD_OUT))
    held[1] = _walked("pace_0.3", robot, fell=True)
    assert shipping_misses(draws, held) == [f"{robot}: fails 1 of its 2 scenarios (pace_0.3)"]


def test_the_summary_says_not_ready_below_the_bar_and_names_the_failing_robots() -> None:
    rs = [_result("bound_0.3", d, d <= 1.0, i) for i, d in enumerate(np.linspace(0.1, 2.0, 10))]
    g = Gauntlet(policy="p", which="wide", robots=10, seed=0, scenarios=["bound_0.3"], bar=0.9, results=rs,
                 wall_s=1.0, workers=1)
    assert not g.ready and g.pass_rate("bound_0.3") == 0.5
    text = summary(g)
    assert text.startswith("# Gauntlet: NOT READY")
    assert "| bound_0.3 | bound | 5/10 (50%) (below the bar) | 5 |" in text
    assert "bound_0.3 on draw 9: fell at 1.00 s" in text and "joint_damping 2" in text
    g.bar = 0.5
    assert g.ready


def _rows(entry: dict) -> list[tuple[str, float]]:
    return [(r["metric"], r["value"]) for r in entry["rows"]]


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_gauntlet_over_two_worker_processes_writes_its_report_and_each_draw_reruns_exactly(
        tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "g"
    code = main(["evaluate", "--gauntlet", "--robots", "3", "--scenario", "bound_0.3", "--scenario", "zero",
                 "--workers", "2", "--out", str(out)])
    text = capsys.readouterr().out
    report = json.loads((out / "results.json").read_text())
    cases = report["cases"]
    assert len(cases) == 2 * (3 + len(HELD_OUT)) and report["workers"] == 2
    rates = {s: [c["passed"] for c in cases if c["scenario"] == s and c["index"] >= 0] for s in ("bound_0.3", "zero")}
    ready = all(sum(v) / len(v) >= 0.9 for v in rates.values()) and all(c["passed"] for c in cases if c["index"] < 0)
    assert code == (0 if ready else 1)
    assert text.startswith("# Gauntlet: READY" if ready else "# Gauntlet: NOT READY")
    assert (out / "gauntlet.md").read_text() in text
    assert sorted(p.name for p in (out / "draws").iterdir()) == sorted(
        [f"draw_{k:03d}.json" for k in range(3)] + [f"{h}.json" for h in HELD_OUT])
    # The same cases in this process, one by one, give the very same figures: the pool changes nothing.
    again = run_gauntlet(build_cases(str(DEFAULT_POLICY), ["bound_0.3"], robots=3)[:2], open_pool(1),
                         policy="p", which="wide", robots=3, seed=0, scenarios=["bound_0.3"], bar=0.9)
    first = [c for c in cases if c["scenario"] == "bound_0.3"][:2]
    assert [[(r.metric, r.value) for r in g.rows] for g in again.results] == [_rows(c) for c in first]
    # A drawn robot's file reruns it exactly through `evaluate --dynamics`.
    draw, seed = load_draw(out / "draws" / "draw_002.json")
    assert draw == build_cases("x", ["zero"], robots=3)[2].draw and seed == 2
    main(["evaluate", "--dynamics", str(out / "draws" / "draw_002.json"), "--scenario", "zero"])
    table = capsys.readouterr().out
    entry = next(c for c in cases if c["scenario"] == "zero" and c["index"] == 2)
    for metric, value in _rows(entry):
        assert re.search(rf"zero\s+{metric}\s+{value:.3f}", table), (metric, value, table)
    assert "robot: noise" in table


def test_gauntlet_and_dynamics_flags_refuse_what_they_cannot_do(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "draw.json"
    bad.write_text(json.dumps({"dynamics": {}, "delay_ticks": -1}))
    for argv, match in ((["evaluate", "--gauntlet", "--hil"], "--hil: not with --gauntlet"),
                        (["evaluate", "--gauntlet", "--trials", "2"], "--trials: not with --gauntlet"),
                        (["evaluate", "--dynamics", "squishy"], "--dynamics: 'squishy' is neither a file nor a named "
                                                                "robot; named robots: nominal, soft_joints"),
                        (["evaluate", "--dynamics", str(bad)], r"draw.json: delay_ticks must be a number >= 0"),
                        (["evaluate", "--dynamics", "heavy_weak", "--hil"], "--dynamics: lockstep only")):
        assert main(argv) == EXIT_ERROR, argv
        err = capsys.readouterr().err
        assert re.search(match, err) and err.count("\n") == 1, (argv, err)
    with pytest.raises(SystemExit) as exc:
        main(["evaluate", "--gauntlet", "--bar", "1.5"])
    assert exc.value.code == EXIT_USAGE
    assert "--bar" in capsys.readouterr().err


def test_the_ranges_source_every_parameter() -> None:
    for p in PARAMS:
        assert p.source and p.nominal[0] <= p.model <= p.nominal[1] or p.name == "restitution", p.name
        assert p.wide[0] <= p.nominal[0] and p.nominal[1] <= p.wide[1], p.name
    assert dataclasses.replace(SimDynamics(), **{p.name: p.model for p in PARAMS}).describe() in (
        "nominal", "joint_damping 0.1, armature 0.01, frictionloss 0.2")
