"""argparse types for the numeric flags of every verb: a value out of range is argparse's one-line usage error.

Each factory returns a function for ``add_argument(type=...)``; it raises :class:`argparse.ArgumentTypeError`,
which the parser turns into ``masq-deploy VERB: error: argument --flag: expected ..., got '...'`` and exit code 2.
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Callable

#: DDS domain ids CycloneDDS accepts: the DDSI-RTPS port mapping (7400 + 250 * id + offsets) runs out of UDP ports
#: above 232.
DDS_DOMAIN_MAX = 232
#: The largest seed numpy's generators take.
SEED_MAX = 2**32 - 1


def whole_number(lo: int, hi: int | None = None) -> Callable[[str], int]:
    """A whole number from ``lo`` to ``hi`` (no upper bound when None)."""
    span = f"from {lo} to {hi}" if hi is not None else f">= {lo}"

    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number {span}, got {text!r}") from None
        if n < lo or (hi is not None and n > hi):
            raise argparse.ArgumentTypeError(f"expected a whole number {span}, got {text!r}")
        return n

    return parse


def number(
    *,
    at_least: float | None = None,
    at_most: float | None = None,
    above: float | None = None,
    below: float | None = None,
    unit: str = "",
) -> Callable[[str], float]:
    """A finite number inside inclusive (``at_least``, ``at_most``) and exclusive (``above``, ``below``) bounds."""
    parts = [
        f"{words} {bound:g}"
        for words, bound in ((">=", at_least), (">", above), ("<=", at_most), ("<", below))
        if bound is not None
    ]
    what = "a number" + (f" of {unit}" if unit else "") + (" " + " and ".join(parts) if parts else "")

    def parse(text: str) -> float:
        try:
            x = float(text)
        except ValueError:
            x = math.nan
        ok = (
            math.isfinite(x)
            and (at_least is None or x >= at_least)
            and (at_most is None or x <= at_most)
            and (above is None or x > above)
            and (below is None or x < below)
        )
        if not ok:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return x

    return parse


#: ``--domain``: a DDS domain id.
dds_domain = whole_number(0, DDS_DOMAIN_MAX)
#: ``--duration`` and other lengths of time that must pass: seconds > 0.
seconds = number(above=0.0, unit="seconds")
#: Delays and noise that may be zero: >= 0.
non_negative = number(at_least=0.0)
#: ``--seed``: what numpy takes.
seed = whole_number(0, SEED_MAX)
#: A TCP/UDP port.
port = whole_number(1, 65535)
#: A process id.
pid = whole_number(1)


def cpu(text: str) -> int:
    """A CPU this process may run on (``--cpu``): pinning to another one would only warn and run unpinned."""
    allowed = sorted(os.sched_getaffinity(0))
    try:
        n = int(text)
    except ValueError:
        n = -1
    if n not in allowed:
        raise argparse.ArgumentTypeError(f"expected a CPU this process may run on ({_spans(allowed)}), got {text!r}")
    return n


def _spans(ids: list[int]) -> str:
    """Sorted ids as runs: ``0-3, 6``."""
    runs: list[list[int]] = []
    for i in ids:
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return ", ".join(f"{a}-{b}" if b > a else f"{a}" for a, b in runs)


def switch(text: str) -> bool:
    """``on`` or ``off`` (a setting turned either way from the command line)."""
    if text not in ("on", "off"):
        raise argparse.ArgumentTypeError(f"expected on or off, got {text!r}")
    return text == "on"
