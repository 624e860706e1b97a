"""What a gauntlet tells a user: pass rates, the failing robots, the parameters the failures depend on, a plot.

:func:`telling_splits` finds, for a set of results, the one threshold on one parameter that best separates the
failed robots from the passed ones (the largest drop in Gini impurity, as a decision stump would): "bound_0.3 fails
in 9 of 11 robots with joint_damping > 1.2, 2 of 19 at or below". It is a pointer for a person, not a model: with
30 robots a split on an unrelated parameter can look telling by chance, so each line gives its counts.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from masq_deploy.evaluation.dynamics_ranges import HELD_OUT, PARAMS
from masq_deploy.evaluation.gauntlet import GAUNTLET_SCENARIOS, CaseResult, Gauntlet
from masq_deploy.evaluation.scenarios import SCENARIOS

#: Parameters a split may use: every drawn dynamics field, the ground, and the sensors.
#: Parameters drawn log-uniform.
LOG_PARAMS = {p.name for p in PARAMS if p.log}
SPLIT_PARAMS = (*(p.name for p in PARAMS), "slope_deg", "rough_m", "step_m", "sensor_noise_std", "delay_ticks")


def param_value(r: CaseResult, name: str) -> float:
    """A result's robot's value of a split parameter."""
    d = r.case.draw
    if name in ("sensor_noise_std", "delay_ticks"):
        return float(getattr(d, name))
    v = getattr(d.dynamics, name)
    model = next((p.model for p in PARAMS if p.name == name), 0.0)
    return float(model if v is None else v)


@dataclasses.dataclass(kw_only=True, frozen=True)
class Split:
    """A threshold on one parameter and how the failures fall on each side of it."""

    param: str
    threshold: float
    #: True: failures gather above the threshold.
    above: bool
    fail_side: int
    n_side: int
    fail_other: int
    n_other: int
    gain: float

    def describe(self, what: str) -> str:
        side, other = (">", "<=") if self.above else ("<=", ">")
        return (f"{what} fails in {self.fail_side} of {self.n_side} robots with {self.param} {side} "
                f"{self.threshold:.3g}, {self.fail_other} of {self.n_other} with {self.param} {other} "
                f"{self.threshold:.3g}")


def _gini(fail: int, n: int) -> float:
    if n == 0:
        return 0.0
    p = fail / n
    return 2.0 * p * (1.0 - p)


def telling_splits(results: Sequence[CaseResult], top: int = 3) -> list[Split]:
    """The ``top`` parameters whose best threshold separates failed from passed robots most, best first; none when
    every robot passed or every one failed.

    Each side of a split holds at least a tenth of the robots (and at least 3): a threshold that sets one robot
    apart says nothing a user can act on.
    """
    fails = np.array([not r.passed for r in results])
    n, nf = len(results), int(fails.sum())
    min_side = max(3, n // 10)
    if n < 2 * min_side or nf in (0, n):
        return []
    base = _gini(nf, n)
    best: list[Split] = []
    for name in SPLIT_PARAMS:
        x = np.array([param_value(r, name) for r in results])
        order = np.argsort(x, kind="stable")
        xs, fs = x[order], fails[order]
        cum = np.cumsum(fs)
        found: Split | None = None
        for i in range(min_side, n - min_side + 1):
            if xs[i] == xs[i - 1]:
                continue
            lo_n, lo_f = i, int(cum[i - 1])
            hi_n, hi_f = n - i, nf - lo_f
            gain = base - (lo_n * _gini(lo_f, lo_n) + hi_n * _gini(hi_f, hi_n)) / n
            if found is None or gain > found.gain + 1e-12:
                above = hi_f / hi_n > lo_f / lo_n
                thr = float(0.5 * (xs[i] + xs[i - 1]))
                side = (hi_f, hi_n, lo_f, lo_n) if above else (lo_f, lo_n, hi_f, hi_n)
                found = Split(param=name, threshold=thr, above=above, fail_side=side[0], n_side=side[1],
                              fail_other=side[2], n_other=side[3], gain=gain)
        if found is not None and found.gain > 0.0:
            best.append(found)
    best.sort(key=lambda s: -s.gain)
    return best[:top]


def count(n: int, noun: str) -> str:
    """``1 robot``, ``30 robots``."""
    return f"{n} {noun}{'' if n == 1 else 's'}"


def summary(g: Gauntlet, plot: str | None = None) -> str:
    """The readiness summary as Markdown: the verdict, pass rates, the held-out robots, what the failures depend
    on, and the failing robots."""
    drawn = g.drawn()
    verdict = "READY" if g.ready else "NOT READY"
    lines = [f"# Gauntlet: {verdict}", "",
             f"Policy `{g.policy}`, {count(g.robots, 'robot')} drawn from the {g.which} set (seed {g.seed}), "
             f"{count(len(g.results), 'case')} in {g.wall_s:.0f} s on {count(g.workers, 'worker')}. Bar: every "
             "scenario passes on "
             f"{g.bar:.0%} of the drawn robots and on every held-out robot.", "",
             "| scenario | gait | drawn robots passed | fell | " + " | ".join(HELD_OUT) + " |",
             "|---|---|---|---|" + "---|" * len(HELD_OUT)]
    gaits = {sc.name: sc.gait for sc in SCENARIOS}
    for s in g.scenarios:
        rs = [r for r in drawn if r.case.scenario == s]
        ok = sum(r.passed for r in rs)
        fell = sum(r.fell_at_s is not None for r in rs)
        mark = "" if g.pass_rate(s) >= g.bar - 1e-12 else " (below the bar)"
        held = [next((("pass" if r.passed else "FAIL") for r in g.held_out()
                      if r.case.scenario == s and r.case.robot == h), "-") for h in HELD_OUT]
        lines.append(f"| {s} | {gaits.get(s, '?')} | {ok}/{len(rs)} ({ok / max(1, len(rs)):.0%}){mark} | {fell} | "
                     + " | ".join(held) + " |")
    by_gait: dict[str, list[CaseResult]] = {}
    for r in drawn:
        by_gait.setdefault(gaits.get(r.case.scenario, "?"), []).append(r)
    lines += ["", "Per gait: " + ", ".join(f"{gait} {sum(r.passed for r in rs)}/{len(rs)}"
                                          for gait, rs in by_gait.items())]
    lines += ["", "## What the failures depend on", ""]
    any_split = False
    for s in g.scenarios:
        rs = [r for r in drawn if r.case.scenario == s]
        failed = sum(not r.passed for r in rs)
        splits = telling_splits(rs, top=1)
        if splits:
            any_split = True
            lines.append(f"- {splits[0].describe(s)}")
        elif failed > 0.8 * len(rs):
            any_split = True
            lines.append(f"- {s} fails on {failed} of {len(rs)} robots: on most robots of this set, not a few")
    pooled = telling_splits(drawn, top=3)
    if pooled:
        any_split = True
        lines.append("- all scenarios together, the most telling parameters: "
                     + "; ".join(f"{sp.param} ({sp.describe('a case')})" for sp in pooled))
    if not any_split:
        lines.append("- no drawn robot failed" if all(r.passed for r in drawn) else "- no parameter separates them")
    if plot:
        lines += ["", f"![pass and fail against the most telling parameters]({plot})"]
    failed = [r for r in g.results if not r.passed]
    if failed:
        lines += ["", "## Failing robots", "",
                  "Rerun one with `masq-deploy evaluate --dynamics DIR/draws/<robot>.json --scenario NAME`.", ""]
        for r in failed:
            lines.append(f"- {r.failure()}; {r.case.draw.describe()}")
    return "\n".join(lines) + "\n"


def plot(g: Gauntlet, path: Path) -> bool:
    """Pass and fail of each scenario against the two most telling parameters (matplotlib); False, with nothing
    written, when matplotlib is missing or no drawn robot failed."""
    drawn = g.drawn()
    pooled = telling_splits(drawn, top=2)
    if not pooled:
        return False
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    xs = pooled[0].param
    ys = pooled[1].param if len(pooled) > 1 else "sensor_noise_std"
    cols = min(3, len(g.scenarios))
    rows = math.ceil(len(g.scenarios) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.4 * rows), squeeze=False)
    for ax, s in zip(axes.flat, g.scenarios, strict=False):
        rs = [r for r in drawn if r.case.scenario == s]
        for ok, marker, colour, label in ((True, "o", "tab:green", "passed"), (False, "x", "tab:red", "failed")):
            pts = [(param_value(r, xs), param_value(r, ys)) for r in rs if r.passed == ok]
            if pts:
                ax.scatter(*zip(*pts, strict=True), marker=marker, c=colour, label=label, s=28)
        ax.set_title(f"{s}: {sum(r.passed for r in rs)}/{len(rs)} passed", fontsize=10)
        ax.set_xlabel(xs)
        ax.set_ylabel(ys)
        # A parameter drawn log-uniform is plotted on a log axis, where its draws spread evenly.
        if xs in LOG_PARAMS:
            ax.set_xscale("log")
        if ys in LOG_PARAMS:
            ax.set_yscale("log")
    for ax in list(axes.flat)[len(g.scenarios):]:
        ax.set_visible(False)
    axes.flat[0].legend(fontsize=8)
    fig.suptitle(f"{g.policy}: {g.robots} robots, {g.which} set")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


#: The bar a candidate must meet to become the bundled reference policy: on the drawn robots every scenario walks
#: without a fall on this share of them and trot 0.5 m/s covers its 4 m on as many; every held-out robot passes its
#: whole table.
SHIP_SHARE = 0.9


def shipping_misses(drawn: Sequence[CaseResult], held_out: Sequence[CaseResult],
                    share: float = SHIP_SHARE) -> list[str]:
    """Where a policy misses the bundled policy's shipping bar, one line each (none: it meets it).

    The gauntlet's own bar (:attr:`Gauntlet.ready`) asks every row of every case; this one asks what a robot
    needs first: that it stays up in every gait, that it trots as far as asked, and that the held-out robots walk
    the whole table.

    Args:
        drawn: The policy's results on the drawn robots (:meth:`Gauntlet.drawn`).
        held_out: Its results on the held-out robots, every scenario of the table.
        share: The share of the draws each scenario must meet it on.
    """
    misses = []
    for s in GAUNTLET_SCENARIOS:
        rs = [r for r in drawn if r.case.scenario == s]
        up = sum(r.fell_at_s is None for r in rs)
        if rs and up < share * len(rs):
            misses.append(f"{s}: walks without a fall on {up}/{len(rs)} draws, below {share:.0%}")
    trot = [r for r in drawn if r.case.scenario == "trot_0.5"]
    far = sum(any(x.metric == "forward_4m" and x.passed for x in r.rows) for r in trot)
    if trot and far < share * len(trot):
        misses.append(f"trot_0.5: covers 4.0 m in 10 s on {far}/{len(trot)} draws, below {share:.0%}")
    for robot in dict.fromkeys(r.case.robot for r in held_out):
        failed = [r.case.scenario for r in held_out if r.case.robot == robot and not r.passed]
        if failed:
            misses.append(f"{robot}: fails {len(failed)} of its {sum(r.case.robot == robot for r in held_out)} "
                          f"scenarios ({', '.join(failed)})")
    return misses
