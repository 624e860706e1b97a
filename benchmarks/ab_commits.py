"""One benchmark at two commits, interleaved on this machine: did a change cost the loop anything?

Checks the base commit out into a temporary git worktree (its compiled modules built in place, as the install builds
them here) and runs ``benchmarks/BENCH`` there and here, in ABBA order
for ``--rounds`` pairs, so both sides meet the same host load. Each run's last line names its figure and its value
(``loop_p99_period_error_us 212.0 us ratio 9.1``); the table gives every run's figures and the median of each side.
With ``--out`` the table goes to a Markdown file with the command, the commits and the machine.

Usage: ``python benchmarks/ab_commits.py --base REV [--rounds 2] [--out FILE] [--bench-from-head] BENCH.py [BENCH
ARGS...]`` (its own options before BENCH.py; everything after it goes to the benchmark). With ``--bench-from-head``
both sides run this checkout's copy of ``benchmarks/``, for a benchmark newer than the base commit. With
``--base-args=ARGS`` the base side's runs get these benchmark arguments too (with ``=``, as they begin with a dash):
``--base HEAD --base-args=--idle-states`` compares one setting against another on the same code.
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from results import commit, machine

REPO = Path(__file__).resolve().parent.parent
#: ``name value [unit] ratio value``: the last line every benchmark here prints.
LAST_LINE = re.compile(r"^(\w+) (\S+)(?: \w+)? ratio (\S+)$")


def build_extensions(tree: Path) -> None:
    """Build a worktree's compiled modules in place, as the install does here (a fresh worktree has none, and its
    package would quietly run its pure-Python fallbacks); nothing to do at a commit without any."""
    if not (tree / "masq_deploy" / "drivers" / "go2" / "_wire.c").exists():
        return
    proc = subprocess.run([sys.executable, "-c", "from setuptools import setup; setup()", "build_ext", "--inplace"],
                          cwd=tree, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"building the compiled modules of {tree} failed:\n{proc.stderr[-2000:]}")


def run(tree: Path, bench: str, args: list[str]) -> tuple[str, float, float]:
    """One run of ``bench`` in ``tree`` (its own package first on the path); its figure's name, value and ratio."""
    env = {"PYTHONPATH": str(tree)}
    proc = subprocess.run(
        [sys.executable, str(tree / "benchmarks" / bench), *args],
        capture_output=True,
        text=True,
        cwd=tree,
        env={**os.environ, **env},
        timeout=1800,
    )
    lines = proc.stdout.strip().splitlines()
    match = LAST_LINE.match(lines[-1]) if lines else None
    if proc.returncode != 0 or match is None:
        tail = (proc.stderr.strip().splitlines() or lines or ["no output"])[-1]
        raise SystemExit(f"{tree.name}: {bench} failed (rc {proc.returncode}): {tail}")
    return match.group(1), float(match.group(2)), float(match.group(3))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--base", required=True, help="the commit to compare against (any git revision)")
    parser.add_argument("bench", help="a script in benchmarks/, e.g. loop_jitter.py")
    parser.add_argument("--rounds", type=int, default=2, help="ABBA pairs (default 2)")
    parser.add_argument("--out", type=Path, default=None, help="also write the table to this Markdown file")
    parser.add_argument("--bench-from-head", action="store_true",
                        help="measure both commits with this checkout's benchmarks/ (for a benchmark the base lacks)")
    parser.add_argument("--base-args", default="",
                        help="further benchmark arguments for the base side's runs only (one string, split as a shell "
                        "would)")
    parser.add_argument("args", nargs=argparse.REMAINDER, help="after --: the benchmark's own arguments")
    opts = parser.parse_args()
    if opts.rounds < 1:
        parser.error(f"--rounds: expected at least 1, got {opts.rounds}")
    bench_args = opts.args[1:] if opts.args[:1] == ["--"] else opts.args
    side_args = {"base": [*bench_args, *shlex.split(opts.base_args)], "head": bench_args}
    base_sha = subprocess.run(["git", "rev-parse", "--short", opts.base], capture_output=True, text=True, cwd=REPO,
                              check=True).stdout.strip()
    head = commit()
    rows: list[tuple[str, str, float, float]] = []
    with tempfile.TemporaryDirectory(prefix="masq-ab-") as tmp:
        base_tree = Path(tmp) / f"base-{base_sha}"
        subprocess.run(["git", "worktree", "add", "--detach", str(base_tree), base_sha], cwd=REPO, check=True,
                       capture_output=True)
        try:
            build_extensions(base_tree)
            if opts.bench_from_head:
                # The same measuring code on both sides: only the package under test differs.
                for script in (REPO / "benchmarks").glob("*.py"):
                    shutil.copyfile(script, base_tree / "benchmarks" / script.name)
            order = [("base", base_tree), ("head", REPO), ("head", REPO), ("base", base_tree)] * opts.rounds
            for side, tree in order:
                name, value, ratio = run(tree, opts.bench, side_args[side])
                rows.append((side, name, value, ratio))
                print(f"{side:4s} {name} {value:g} ratio {ratio:g}", flush=True)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(base_tree)], cwd=REPO, capture_output=True)
    med = {side: statistics.median(v for s, _, v, _ in rows if s == side) for side in ("base", "head")}
    name = rows[0][1]
    base_label = base_sha + (f" with {opts.base_args}" if opts.base_args else "")
    summary = f"{name}: base {base_label} median {med['base']:g}, head {head} median {med['head']:g}, " \
              f"head/base {med['head'] / med['base']:.2f}"
    print(summary)
    if opts.out is not None:
        argv = " ".join(sys.argv[1:])
        table = "\n".join(f"| {s} | {v:g} | {r:g} |" for s, _, v, r in rows)
        opts.out.parent.mkdir(parents=True, exist_ok=True)
        opts.out.write_text(
            f"# {opts.bench} at {base_label} and {head}\n\n"
            f"Generated by `python benchmarks/ab_commits.py {argv}` on {machine()}, runs in ABBA order.\n\n"
            f"| side | {name} | the benchmark's own ratio |\n|---|---|---|\n{table}\n\n{summary}\n",
            encoding="utf-8",
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
