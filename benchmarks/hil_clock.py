"""The HIL dry run on each clock, on a quiet or a loaded host: does it finish, and how fast does it run?

Runs the README's main job (``masq-deploy dry-run --auto --duration 8``, the bundled policy) ``--runs`` times on
the fake robot's simulated clock (``--clock sim``, the default) and ``--wall-runs`` times in real time
(``--clock wall``), optionally beside ``--hogs`` CPU hogs (``python3 -c 'while 1: pass'``, one per core for the
issue's load). A run counts as clean when it exits 0, ends ``finished`` in PASSIVE, and its events show it stood,
walked (POLICY) and sat. Prints one line per run and a summary with the ratio of clean runs and of wall time,
sim against wall, measured in this run; with ``--out`` it also writes them as a Markdown file with the command,
the commit and the machine.

The real-time factor is simulated seconds (ticks x 2 ms) over the process's whole wall time, start-up (imports,
policy load, DDS discovery) included: a lower bound on the loop's own.

Usage: ``python benchmarks/hil_clock.py [--runs 20] [--wall-runs 5] [--hogs 2] [--out docs/results/hil_clock.md]``
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from results import commit, machine

REPO = Path(__file__).resolve().parent.parent
COMMAND = ["dry-run", "--auto", "--duration", "8"]


def one_run(clock: str, runs_dir: Path) -> dict:
    """One dry run on ``clock``; what it printed, read back."""
    out_dir = Path(tempfile.mkdtemp(dir=runs_dir))
    cmd = [sys.executable, "-m", "masq_deploy.cli", *COMMAND, "--clock", clock, "--runs", str(out_dir)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=REPO)
    wall = time.perf_counter() - t0
    text = proc.stdout
    ended = re.search(r"^ended: (.*)$", text, re.M)
    ticks = re.search(r"^ticks (\d+) at (\d+) Hz", text, re.M)
    latency = re.search(r"^command latency .*: median (\S+), p95 (\S+), max (\S+) ticks", text, re.M)
    events = [json.loads(line) for f in out_dir.glob("*/events.jsonl") for line in f.read_text().splitlines()]
    moves = {f"{ev['from']} -> {ev['to']}" for ev in events if ev.get("kind") == "transition"}
    walked = {"PASSIVE -> STAND", "STAND -> POLICY", "POLICY -> SIT"} <= moves
    sim_s = int(ticks.group(1)) / int(ticks.group(2)) if ticks else 0.0
    clean = proc.returncode == 0 and ended is not None and ended.group(1) == "finished (mode PASSIVE)" and walked
    return {
        "clock": clock,
        "rc": proc.returncode,
        "ended": ended.group(1) if ended else (proc.stderr.strip().splitlines() or ["no output"])[-1],
        "walked": walked,
        "clean": clean,
        "wall_s": wall,
        "sim_s": sim_s,
        "rtf": sim_s / wall if wall else 0.0,
        "latency_max": latency.group(3) if latency else "-",
    }


def start_hogs(n: int) -> list[subprocess.Popen]:
    """``n`` busy-looping processes, one per core for the issue's load."""
    return [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(n)]


def summarize(rows: list[dict], clock: str) -> dict:
    mine = [r for r in rows if r["clock"] == clock]
    if not mine:
        return {"n": 0, "clean": 0, "wall_s": 0.0, "rtf_min": 0.0, "rtf_median": 0.0}
    rtf = sorted(r["rtf"] for r in mine)
    return {"n": len(mine), "clean": sum(r["clean"] for r in mine),
            "wall_s": sum(r["wall_s"] for r in mine) / len(mine), "rtf_min": rtf[0], "rtf_median": rtf[len(rtf) // 2]}


def main() -> int:
    """Run, print, and write the results."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5, help="dry runs on simulated time (default 5)")
    ap.add_argument("--wall-runs", type=int, default=3, help="dry runs in real time, the baseline (default 3)")
    ap.add_argument("--hogs", type=int, default=0, help="CPU hogs beside the runs (default 0; one per core: nproc)")
    ap.add_argument("--out", type=Path, default=None, help="also write the results here (Markdown)")
    args = ap.parse_args()

    rows: list[dict] = []
    hogs = start_hogs(args.hogs)
    try:
        with tempfile.TemporaryDirectory(prefix="masq-hil-clock-") as tmp:
            for clock, n in (("sim", args.runs), ("wall", args.wall_runs)):
                for i in range(n):
                    r = one_run(clock, Path(tmp))
                    rows.append(r)
                    print(f"{clock} {i + 1}/{n}: {'clean' if r['clean'] else 'FAILED'} rc {r['rc']}, {r['ended']}, "
                          f"wall {r['wall_s']:.1f} s, sim {r['sim_s']:.1f} s, rtf {r['rtf']:.2f}, "
                          f"latency max {r['latency_max']} ticks", flush=True)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    sim, wall = summarize(rows, "sim"), summarize(rows, "wall")
    lines = [
        f"clean runs: sim {sim['clean']}/{sim['n']}, wall {wall['clean']}/{wall['n']}, beside {args.hogs} CPU hogs",
        f"real-time factor on sim time: median {sim['rtf_median']:.2f}, min {sim['rtf_min']:.2f} "
        "(start-up included)",
    ]
    if sim["n"] and wall["n"]:
        lines.append(f"mean wall time per run: sim {sim['wall_s']:.1f} s, wall {wall['wall_s']:.1f} s, "
                     f"ratio sim/wall {sim['wall_s'] / wall['wall_s']:.2f} x")
    print("\n".join(lines))
    if args.out is not None:
        write(args, rows, lines)
    return 0 if sim["clean"] == sim["n"] else 1


def write(args: argparse.Namespace, rows: list[dict], lines: list[str]) -> None:
    """The results as Markdown, with how they were made."""
    argv = " ".join(sys.argv[1:])
    doc = [
        "# The HIL dry run on each clock",
        "",
        f"Generated by `python benchmarks/hil_clock.py {argv}` at commit {commit()} on {machine()}, "
        f"{time.strftime('%Y-%m-%d', time.gmtime())}. Each run is `masq-deploy {' '.join(COMMAND)} --clock CLOCK`; "
        "clean means exit 0, ended `finished` in PASSIVE, and it stood, walked and sat.",
        "",
        *[f"- {line}" for line in lines],
        "",
        "| clock | run | clean | exit | ended | wall (s) | sim (s) | real-time factor | latency max (ticks) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    count: dict[str, int] = {}
    for r in rows:
        count[r["clock"]] = count.get(r["clock"], 0) + 1
        doc.append(f"| {r['clock']} | {count[r['clock']]} | {'yes' if r['clean'] else 'no'} | {r['rc']} | "
                   f"{r['ended'].replace('|', '/')} | {r['wall_s']:.1f} | {r['sim_s']:.1f} | {r['rtf']:.2f} | "
                   f"{r['latency_max']} |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(doc) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    raise SystemExit(main())
