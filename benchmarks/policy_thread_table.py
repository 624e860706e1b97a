"""The HIL scenario table with the policy on its own thread and inline, side by side, written as a results file.

Runs ``masq-deploy evaluate --hil`` (the run path over DDS against ``masq-deploy sim``, on the fake robot's
simulated clock) twice on the bundled policy unless ``--policy``: as ``run`` steps it, on a thread of its own with
its targets one tick after their state, and with ``--policy-inline``, on the control thread the same tick. Each row's
value and verdict are shown for both, with the command latency each measured from the fake robot's command log.
The exit code is 1 when a row failed with the thread.

Usage: ``python benchmarks/policy_thread_table.py [--policy FILE] [--out docs/results/policy_thread_hil.md]``
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

from results import provenance, publish

REPO = Path(__file__).resolve().parent.parent
#: One row of an evaluation table: scenario, metric, value, target, pass (and the scenario's wall time on its first).
ROW = re.compile(r"^(\S+)\s+(\S+)\s+(-?[\d.]+|nan|inf|-inf)\s+(.*?)\s+(yes|no)(?:\s+[\d.]+)?\s*$")
#: The notes' command latency line.
LATENCY = re.compile(r"^command latency over DDS .*?: (median .*)$", re.MULTILINE)


def rows_of(table: str) -> dict[tuple[str, str], tuple[str, str, bool]]:
    """(scenario, metric) -> (value, target, passed), from a printed evaluation table."""
    out = {}
    for line in table.splitlines():
        m = ROW.match(line)
        if m and m[1] != "scenario":
            out[(m[1], m[2])] = (m[3], m[4], m[5] == "yes")
    if not out:
        raise ValueError("the evaluation printed no table rows")
    return out


def evaluate(flags: list[str]) -> tuple[str, float, int]:
    """``masq-deploy evaluate --hil`` with ``flags``: its printed table, wall time (s) and exit code."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "masq_deploy.cli", "evaluate", "--hil", *flags],
                          capture_output=True, text=True, timeout=3600, cwd=REPO)
    wall = time.perf_counter() - t0
    if proc.returncode not in (0, 1) or not proc.stdout.strip():
        sys.stderr.write(proc.stdout + proc.stderr)
        raise SystemExit(f"error: masq-deploy evaluate --hil {' '.join(flags)} exited {proc.returncode}")
    return proc.stdout.rstrip().replace(f"{REPO}/", ""), wall, proc.returncode


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", type=Path, help="an exported policy (default: the bundled one)")
    parser.add_argument("--out", type=Path, help="write the results file here (docs/results/policy_thread_hil.md)")
    args = parser.parse_args()
    base = ["--policy", str(args.policy.resolve())] if args.policy else []
    runs = {name: evaluate(base + extra) for name, extra in (("thread", []), ("inline", ["--policy-inline"]))}
    rows = {name: rows_of(table) for name, (table, _, _) in runs.items()}
    if rows["thread"].keys() != rows["inline"].keys():
        raise SystemExit("error: the two tables have different rows")

    lines = ["| scenario | metric | thread | inline | target |", "|---|---|---|---|---|"]
    for key, (value, target, ok) in rows["thread"].items():
        other, _, ok_inline = rows["inline"][key]
        mark = {True: "", False: " **FAIL**"}
        lines.append(f"| {key[0]} | {key[1]} | {value}{mark[ok]} | {other}{mark[ok_inline]} | {target} |")
    passed = {name: (sum(ok for _, _, ok in r.values()), len(r)) for name, r in rows.items()}
    latency = {name: (m[1] if (m := LATENCY.search(table)) else "not measured") for name, (table, _, _) in runs.items()}

    me = "python benchmarks/policy_thread_table.py" + (f" --policy {args.policy}" if args.policy else "")
    if args.out is not None:
        me += f" --out {args.out}"
    day = datetime.now(timezone.utc).strftime("%Y-%m-%d")
    text = "\n".join([
        "# The HIL scenario table with the policy on its own thread and inline",
        "",
        f"{provenance(me)[:-1]}, {day}. It ran `masq-deploy evaluate --hil` (the run path over DDS against "
        "`masq-deploy sim`, in lockstep on the fake robot's simulated clock, each scenario started lying and stood "
        "up by STAND; the metrics come from the simulator's ground truth) with the policy on its own thread, as "
        "`run` steps it, and with `--policy-inline`.",
        "",
        *(f"- {name}: {passed[name][0]}/{passed[name][1]} rows pass, exit code {runs[name][2]}, "
          f"{runs[name][1]:.0f} s wall; command latency (state tick to motors, 2 ms ticks): {latency[name]}"
          for name in runs),
        "",
        *lines,
        "",
    ])
    publish(text, args.out)
    print(f"policy_thread_rows_passed {passed['thread'][0]}/{passed['thread'][1]} inline "
          f"{passed['inline'][0]}/{passed['inline'][1]}")
    return runs["thread"][2]


if __name__ == "__main__":
    sys.exit(main())
