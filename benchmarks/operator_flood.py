"""An operator flood against a walking dry run: does the loop keep its period, stay up, and honour the e-stop?

Each run is ``masq-deploy dry-run --auto --clock wall`` (the fake robot in real time, in its own process) with the
zenoh link on loopback. This process joins as an operator, waits on the robot's telemetry until it walks (POLICY),
then either lets it walk ``--flood-s`` seconds (the baseline) or starts a second process that floods ``cmd/mode``
(``policy``, already the mode) and ``cmd/twist`` (the walking command) as fast as it can for as long, both valid
and numbered like an operator's. At the end it sends one e-stop, and the run ends in DAMPING.

Per run it reads the run directory: the loop's period error (``timing.json``, p99 and max over the run), the
events (a fault before the e-stop is a fall or worse; the e-stop's DAMPING transition is the tick that honoured
it), and the link's counts (``remote.json``: taken, refused per reason, and when it handed the e-stop to the
loop). The e-stop counts as honoured on the next tick when the transition's tick started within one period,
plus that run's p99 lateness, after the hand-over (or before it: a tick reads e-stops after the robot's state,
so the one that started just before the hand-over may already take it). The telemetry gives the largest roll
and pitch while walking.

Baseline and flood runs alternate (``--pairs`` of each); ratios are the flood's against the baseline measured in
this run. The flooder runs under SCHED_IDLE by default (``--flood-priority``): on a robot the flood comes from
another computer, and what this measures is the robot's process, not the flooder's share of a 2-core host. The
receiving side (zenoh's threads and the link's readers, in the robot's process) runs as the link sets it up.

Usage: ``python benchmarks/operator_flood.py [--pairs 3] [--flood-s 10] [--out docs/results/operator_flood.md]``
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from results import commit, machine

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests" / "remote"))

import zenoh  # noqa: E402
from link_helpers import free_endpoint  # noqa: E402

from masq_deploy.config import load_robot_config  # noqa: E402
from masq_deploy.errors import MasqDeployError  # noqa: E402
from masq_deploy.remote import messages as m  # noqa: E402
from masq_deploy.remote.link_config import LinkConfig, RemoteLinkError, open_session  # noqa: E402
from masq_deploy.remote.operator_link import OperatorLink, TelemetryListener  # noqa: E402

#: The walking command (m/s, m/s, rad/s); the flood's twists repeat it.
COMMAND = (0.3, 0.0, 0.0)
#: Acceptance: p99 period error with the flood within this factor of the baseline's.
P99_RATIO_LIMIT = 1.5


def _idle() -> None:
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))


#: How the flooding process is scheduled: ``idle`` (SCHED_IDLE: it runs only on CPU time nothing else wants, as a
#: flood from another computer takes none of the robot's), ``nice`` (nice 19) or ``normal`` (as the robot's own).
PRIORITIES = {"idle": _idle, "nice": lambda: os.nice(19), "normal": None}


def cpu_times() -> tuple[int, int]:
    """(steal, total) jiffies of all CPUs so far: the share a hypervisor took from this machine."""
    fields = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    return (fields[7] if len(fields) > 7 else 0), sum(fields[:8])


# ---- the flooder (a process of its own) ---------------------------------------------------------------
def flood(endpoint: str, seconds: float) -> None:
    """Put cmd/mode and cmd/twist as fast as one Python thread can for ``seconds``; print what was sent."""
    for attempt in range(20):  # scheduled idle on a busy host, its first connection may time out
        try:
            session = open_session(LinkConfig.for_operator(endpoint))
            break
        except RemoteLinkError:
            if attempt == 19:
                raise
            time.sleep(0.25)
    token = session.liveliness().declare_token("masq/go2/operator/flooder")
    cc = zenoh.CongestionControl
    twist = session.declare_publisher("masq/go2/cmd/twist", congestion_control=cc.DROP, express=True)
    mode = session.declare_publisher("masq/go2/cmd/mode", congestion_control=cc.DROP)
    sid = m.new_session_id()
    vx, vy, wz = COMMAND
    twist_body = f'{{"v":1,"vx":{vx},"vy":{vy},"wz":{wz},"sid":"{sid}","seq":%d}}'
    mode_body = f'{{"v":1,"action":"policy","sid":"{sid}","seq":%d}}'
    n = 0
    t0 = time.monotonic()
    t_end = t0 + seconds
    while time.monotonic() < t_end:
        for _ in range(200):
            n += 1
            mode.put((mode_body % n).encode())
            twist.put((twist_body % n).encode())
    elapsed = time.monotonic() - t0
    print(json.dumps({"mode": n, "twist": n, "seconds": round(elapsed, 3), "per_s": round(2 * n / elapsed)}),
          flush=True)
    token.undeclare()
    session.close()


# ---- one run ------------------------------------------------------------------------------------------
class Watch:
    """The benchmark's operator: telemetry (mode, roll and pitch) and the one e-stop."""

    def __init__(self, endpoint: str, timeout_s: float = 90.0) -> None:
        self.lock = threading.Lock()
        self.mode = None
        self.walking_tilt = 0.0
        self.modes: list[str] = []
        deadline = time.monotonic() + timeout_s
        while True:  # the robot's link opens once the dry run has started the fake robot and loaded the policy
            try:
                self.link = OperatorLink(LinkConfig.for_operator(endpoint), name="benchmark").open()
                break
            except MasqDeployError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        self.listener = TelemetryListener(self.link.session, on_state=self._state)

    def _state(self, s: dict) -> None:
        with self.lock:
            self.mode = s["mode"]
            if not self.modes or self.modes[-1] != s["mode"]:
                self.modes.append(s["mode"])
            if s["mode"] == "POLICY":
                roll, pitch = (abs(v) if v is not None else 0.0 for v in s["rpy"][:2])
                self.walking_tilt = max(self.walking_tilt, roll, pitch)

    def wait_mode(self, mode: str, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.mode == mode:
                return True
            time.sleep(0.05)
        return False

    def close(self) -> None:
        self.listener.close()
        self.link.close()


def one_run(kind: str, args: argparse.Namespace, runs_dir: Path) -> dict:
    """A walking dry run, flooded or not, ended by one e-stop; what its run directory says."""
    ep = free_endpoint()
    out = Path(tempfile.mkdtemp(dir=runs_dir))
    cmd = [sys.executable, "-m", "masq_deploy.cli", "dry-run", "--auto", "--clock", "wall", "--no-record",
           "--duration", str(args.flood_s + 60), "--command", ",".join(map(str, COMMAND)),
           "--zenoh-listen", ep, "--runs", str(out / "runs")]
    log = open(out / "dry-run.log", "w")  # noqa: SIM115 (closed below, after the process)
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
    row: dict = {"kind": kind, "flood": None}
    steal0, total0 = cpu_times()
    watch = None
    try:
        watch = Watch(ep)
        if not watch.wait_mode("POLICY", 120.0):
            raise RuntimeError(f"the dry run never walked (modes seen {watch.modes}); see {out / 'dry-run.log'}")
        time.sleep(1.0)
        if kind == "flood":
            flooder = subprocess.Popen(
                [sys.executable, __file__, "--flooder", ep, str(args.flood_s)],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                preexec_fn=PRIORITIES[args.flood_priority],
            )
            fout, ferr = flooder.communicate(timeout=args.flood_s + 60)
            if flooder.returncode == 0:
                row["flood"] = json.loads(fout.strip().splitlines()[-1])
            else:  # the run ended first (a fault): the row says so
                row["flood"] = {"mode": 0, "twist": 0, "seconds": 0.0, "per_s": 0}
                print(f"the flooder failed: {(ferr.strip().splitlines() or ['?'])[-1]}", flush=True)
        else:
            time.sleep(args.flood_s)
        row["mode_before_estop"] = watch.mode
        watch.link.send_estop("benchmark: end of the flood window")
        proc.wait(timeout=60)
    finally:
        if watch is not None:
            row["walking_tilt"] = watch.walking_tilt
            watch.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        log.close()
    steal1, total1 = cpu_times()
    row["steal_pct"] = 100.0 * (steal1 - steal0) / max(total1 - total0, 1)
    run = next((out / "runs").iterdir())
    timing = json.loads((run / "timing.json").read_text())
    events = [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]
    remote = json.loads((run / "remote.json").read_text())
    robot = load_robot_config("go2")
    period = 1.0 / robot.rates.command_hz
    estop = next((e for e in events if e["kind"] == "transition" and e["mode"] == "DAMPING"
                  and "estop: remote e-stop" in e["reason"]), None)
    # A fault latches DAMPING: any entry into it but the e-stop's is a fall (tilt) or worse.
    faults = [e for e in events if e["kind"] == "transition" and e["mode"] == "DAMPING" and e is not estop]
    p99 = timing["period_error"]["p99_us"] / 1e6
    delay = estop["t"] - remote["estop_at"] if estop is not None and remote.get("estop_at") is not None else None
    row.update(
        p99_us=timing["period_error"]["p99_us"],
        max_ms=timing["period_error"]["max_us"] / 1e3,
        overruns=timing["overruns"],
        ticks=timing["ticks"],
        # "POLICY -> DAMPING: tilt: roll ..." -> "tilt"
        faults=[e["reason"].split(": ", 2)[1] if e["reason"].count(": ") >= 2 else e["reason"] for e in faults],
        estop_delay_ms=None if delay is None else delay * 1e3,
        # Negative: the tick that started just before the hand-over took it (it reads e-stops after the state).
        estop_next_tick=delay is not None and delay <= period + p99,
        fell=any(f == "tilt" for f in faults) or row.get("walking_tilt", 0.0) > robot.safety.tilt_limit,
        received=remote.get("received", {}),
        dropped=remote.get("dropped", {}),
        missed=remote.get("missed", 0),
        exit=proc.returncode,
        log=str(out / "dry-run.log"),
    )
    if estop is None:
        print(f"no e-stop transition in {run / 'events.jsonl'}: {[e['reason'] for e in events][-5:]}", flush=True)
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=3, help="baseline and flood runs, alternating (default 3 of each)")
    ap.add_argument("--flood-s", type=float, default=10.0, help="seconds of flood (or of quiet walking) per run")
    ap.add_argument("--flood-priority", choices=sorted(PRIORITIES), default="idle",
                    help="scheduling of the flooding process: idle (default; SCHED_IDLE), nice (19) or normal")
    ap.add_argument("--out", type=Path, default=None, help="also write the results here (Markdown)")
    ap.add_argument("--keep", action="store_true", help="keep the run directories and logs (printed)")
    ap.add_argument("--flooder", nargs=2, metavar=("ENDPOINT", "SECONDS"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.flooder:
        flood(args.flooder[0], float(args.flooder[1]))
        return 0

    rows: list[dict] = []
    tmp = Path(tempfile.mkdtemp(prefix="masq-operator-flood-"))
    try:
        for i in range(args.pairs):
            for kind in ("baseline", "flood"):
                r = one_run(kind, args, tmp)
                rows.append(r)
                print(line(r, i + 1, args.pairs), flush=True)
    finally:
        if args.keep:
            print(f"run directories kept in {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    lines = summary(rows)
    print("\n".join(lines))
    if args.out is not None:
        write(args, rows, lines)
    ok = all(not r["fell"] and not r["faults"] and r["estop_next_tick"] for r in rows)
    ok = ok and ratio(rows, "p99_us") <= P99_RATIO_LIMIT
    return 0 if ok else 1


def _ms(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def line(r: dict, i: int, n: int) -> str:
    f = r["flood"]
    sent = f"{f['mode'] + f['twist']} sent at {f['per_s']}/s, " if f else ""
    refused = sum(r["dropped"].values())
    return (f"{r['kind']} {i}/{n}: p99 {r['p99_us']:.1f} us, max {r['max_ms']:.2f} ms, overruns {r['overruns']}, "
            f"{sent}taken {sum(r['received'].values())}, refused {refused} {r['dropped']}, missed {r['missed']}, "
            f"e-stop after {_ms(r['estop_delay_ms'])} ms ({'next tick' if r['estop_next_tick'] else 'LATE'}), "
            f"tilt {r['walking_tilt']:.2f} rad, {'FELL' if r['fell'] else 'no fall'}, host steal {r['steal_pct']:.1f} %"
            + (f", fault before the e-stop: {', '.join(r['faults'])}" if r["faults"] else ""))


def _median(rows: list[dict], kind: str, key: str) -> float:
    return statistics.median(r[key] for r in rows if r["kind"] == kind)


def ratio(rows: list[dict], key: str) -> float:
    return _median(rows, "flood", key) / max(_median(rows, "baseline", key), 1e-9)


def summary(rows: list[dict]) -> list[str]:
    flood = [r for r in rows if r["kind"] == "flood"]
    rate = round(statistics.median(r["flood"]["per_s"] for r in flood))
    p99r, maxr = ratio(rows, "p99_us"), ratio(rows, "max_ms")
    period_us = 1e6 / load_robot_config("go2").rates.command_hz
    base, flooded = _median(rows, "baseline", "p99_us"), _median(rows, "flood", "p99_us")
    return [
        f"p99 period error: baseline median {base:.1f} us, flood median {flooded:.1f} us "
        f"({100 * base / period_us:.1f} % and {100 * flooded / period_us:.1f} % of the {period_us:.0f} us period), "
        f"ratio flood/baseline {p99r:.2f} x "
        f"({'within' if p99r <= P99_RATIO_LIMIT else 'OVER'} {P99_RATIO_LIMIT} x)",
        f"max period error: baseline median {_median(rows, 'baseline', 'max_ms'):.2f} ms, flood median "
        f"{_median(rows, 'flood', 'max_ms'):.2f} ms, ratio {maxr:.2f} x",
        f"flood: median {rate} messages/s (cmd/mode and cmd/twist) for the window",
        f"falls: {sum(r['fell'] for r in rows)} of {len(rows)} runs; other faults before the e-stop: "
        + (", ".join(f"{r['kind']}: {', '.join(r['faults'])}" for r in rows if r["faults"]) or "none"),
        f"e-stop honoured on the next tick: {sum(r['estop_next_tick'] for r in rows)} of {len(rows)} runs "
        f"(delay max {_ms(max((r['estop_delay_ms'] or 0.0) for r in rows))} ms)",
    ]


def write(args: argparse.Namespace, rows: list[dict], lines: list[str]) -> None:
    argv = " ".join(sys.argv[1:])
    doc = [
        "# An operator flood against a walking dry run",
        "",
        f"Generated by `python benchmarks/operator_flood.py {argv}` at commit {commit()} on {machine()}, "
        f"{time.strftime('%Y-%m-%d', time.gmtime())}. Each run is `masq-deploy dry-run --auto --clock wall "
        f"--no-record --command {','.join(map(str, COMMAND))} --zenoh-listen tcp/127.0.0.1:PORT`, walking for "
        f"{args.flood_s:g} s either quietly (baseline) or under a flood of valid `cmd/mode` and `cmd/twist` from a "
        f"second process (scheduled {args.flood_priority}), then stopped by one e-stop. Period error is over the whole "
        "run (`timing.json`); the e-stop delay is from the link handing it to the loop to the tick that entered "
        "DAMPING.",
        "",
        *[f"- {x}" for x in lines],
        "",
        "| run | p99 (us) | max (ms) | overruns | flood sent (msg/s) | taken | refused | e-stop delay (ms) | "
        "next tick | walking tilt (rad) | fall | fault before the e-stop | host steal (%) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    count: dict[str, int] = {}
    for r in rows:
        count[r["kind"]] = count.get(r["kind"], 0) + 1
        f = r["flood"]
        refused = ", ".join(f"{k} {v}" for k, v in sorted(r["dropped"].items())) or "0"
        doc.append(
            f"| {r['kind']} {count[r['kind']]} | {r['p99_us']:.1f} | {r['max_ms']:.2f} | {r['overruns']} | "
            f"{f['per_s'] if f else '-'} | {sum(r['received'].values())} | {refused} | {_ms(r['estop_delay_ms'])} | "
            f"{'yes' if r['estop_next_tick'] else 'no'} | {r['walking_tilt']:.2f} | {'yes' if r['fell'] else 'no'} | "
            f"{', '.join(r['faults']) or '-'} | {r['steal_pct']:.1f} |"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(doc) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    raise SystemExit(main())
