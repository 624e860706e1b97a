"""LowState -> LowCmd round trip over CycloneDDS on loopback, between two processes, at 500 Hz.

A "robot" process publishes LowState at 500 Hz (its sequence number in ``tick``) and times how long each one
takes to come back as a LowCmd carrying that number in ``reserve``. The "controller" (this process) answers
every LowState: decode, check the CRC, build the LowCmd, CRC, encode, publish. Run twice in the same
invocation: with the fast numpy codec, and with cyclonedds-python's generic serializer as the baseline.

    python benchmarks/dds_roundtrip.py [--seconds 10]

Last line: ``dds_roundtrip_p99_us <fast p99> us ratio <generic p99 / fast p99>``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

from cyclonedds.core import InstanceState, ReadCondition, SampleState, ViewState, WaitSet  # noqa: E402
from cyclonedds.domain import DomainParticipant  # noqa: E402
from cyclonedds.pub import DataWriter  # noqa: E402
from cyclonedds.sub import DataReader  # noqa: E402
from cyclonedds.topic import Topic  # noqa: E402
from cyclonedds.util import duration  # noqa: E402
from dds_helpers import free_domain, loopback_dds  # noqa: E402

from masq_deploy.drivers.go2.codec import LowCmdBuffer, LowStateBuffer  # noqa: E402
from masq_deploy.drivers.go2.dds_raw import take_raw, write_raw  # noqa: E402
from masq_deploy.drivers.go2.msgs import LowCmd_, LowState_  # noqa: E402
from masq_deploy.drivers.go2.rpc import READER_QOS, WRITER_QOS  # noqa: E402


def _endpoints(domain: int, reader_type, writer_type, read_topic: str, write_topic: str):

    dp = DomainParticipant(domain)
    reader = DataReader(dp, Topic(dp, read_topic, reader_type), qos=READER_QOS)
    writer = DataWriter(dp, Topic(dp, write_topic, writer_type), qos=WRITER_QOS)
    # Block until data arrives instead of sleep-polling, so the answer goes out as soon as it can.
    waitset = WaitSet(dp)
    waitset.attach(ReadCondition(reader, SampleState.Any | ViewState.Any | InstanceState.Any))
    return dp, reader, writer, waitset


def robot(domain: int, seconds: float, mode: str) -> None:
    """Publish LowState at 500 Hz and time the answers."""

    loopback_dds()
    dp, reader, writer, waitset = _endpoints(domain, LowCmd_, LowState_, "rt/lowcmd", "rt/lowstate")
    while writer.get_publication_matched_status().current_count == 0 or \
            reader.get_subscription_matched_status().current_count == 0:
        time.sleep(0.01)
    time.sleep(0.3)
    n = int(seconds * 500)
    sent = np.full(n, np.nan)
    rtt = np.full(n, np.nan)
    state = LowStateBuffer()
    state.q[:12] = np.linspace(-1, 1, 12)
    rx = LowCmdBuffer()

    def receive() -> None:
        if mode == "fast":
            seqs = [int(rx.reserve) for f in take_raw(reader, 32) if rx.update(f).crc_ok()]
        else:
            seqs = [int(m.reserve) for m in reader.take(N=32) if isinstance(m, LowCmd_)]
        now = time.perf_counter()
        for s in seqs:
            if 0 <= s < n and np.isnan(rtt[s]):
                rtt[s] = now - sent[s]

    # One thread: publish on the 2 ms schedule, and poll for answers in between (a second Python thread
    # would wait for the GIL and add its switch interval to every round trip).
    t0 = time.perf_counter()
    for k in range(n):
        deadline = t0 + k * 0.002
        while (now := time.perf_counter()) < deadline:
            waitset.wait(duration(microseconds=max(1, int((deadline - now) * 1e6))))
            receive()
        state.tick = k
        sent[k] = time.perf_counter()
        write_raw(writer, state.encode())
    end = time.perf_counter() + 0.2
    while time.perf_counter() < end:
        receive()
        time.sleep(0.0005)
    got = rtt[~np.isnan(rtt)]
    print(json.dumps({"mode": mode, "sent": n, "answered": int(got.size),
                      "median_us": float(np.median(got) * 1e6) if got.size else None,
                      "p99_us": float(np.percentile(got, 99) * 1e6) if got.size else None,
                      "max_us": float(got.max() * 1e6) if got.size else None}), flush=True)


def controller(domain: int, seconds: float, mode: str) -> dict:
    """Answer every LowState with a LowCmd; returns the per-message costs."""

    dp, reader, writer, waitset = _endpoints(domain, LowState_, LowCmd_, "rt/lowstate", "rt/lowcmd")
    rx, tx = LowStateBuffer(), LowCmdBuffer()
    tx.set_low_level_header()
    tx.set_motors_stopped()
    tx.mode[:12] = 1
    generic_cmd = tx.to_idl()
    costs = []
    deadline = time.monotonic() + seconds + 5.0
    while time.monotonic() < deadline:
        if mode == "fast":
            frames = take_raw(reader, 32)
            for f in frames:
                t = time.perf_counter()
                if not rx.update(f).crc_ok():
                    continue
                tx.q[:12] = rx.q[:12]
                tx.kp[:12] = 20.0
                tx.reserve = int(rx.tick)
                write_raw(writer, tx.encode())
                costs.append(time.perf_counter() - t)
        else:
            for m in reader.take(N=32):
                if not isinstance(m, LowState_):
                    continue
                t = time.perf_counter()
                generic_cmd.reserve = m.tick
                for i in range(12):
                    generic_cmd.motor_cmd[i].q = m.motor_state[i].q
                writer.write(generic_cmd)
                costs.append(time.perf_counter() - t)
        waitset.wait(duration(milliseconds=10))
    c = np.array(costs) * 1e6
    return {"n": int(c.size), "median_us": float(np.median(c)), "p99_us": float(np.percentile(c, 99))}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--role", choices=["robot"], default=None, help=argparse.SUPPRESS)
    parser.add_argument("--mode", choices=["fast", "generic"], default="fast", help=argparse.SUPPRESS)
    parser.add_argument("--domain", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.role == "robot":
        robot(args.domain, args.seconds, args.mode)
        return 0
    loopback_dds()
    results = {}
    for mode in ("fast", "generic"):
        domain = free_domain()
        proc = subprocess.Popen([sys.executable, __file__, "--role", "robot", "--mode", mode, "--domain", str(domain),
                                 "--seconds", str(args.seconds)], stdout=subprocess.PIPE, text=True)
        ctrl = controller(domain, args.seconds, mode)
        out, _ = proc.communicate(timeout=args.seconds + 30)
        results[mode] = {"roundtrip": json.loads(out.strip().splitlines()[-1]), "controller": ctrl}

    for mode, r in results.items():
        rt, c = r["roundtrip"], r["controller"]
        print(f"{mode:8s} round trip median {rt['median_us']:8.1f} us  p99 {rt['p99_us']:8.1f} us  max "
              f"{rt['max_us']:8.1f} us  answered {rt['answered']}/{rt['sent']}; controller work per message "
              f"median {c['median_us']:6.1f} us  p99 {c['p99_us']:6.1f} us")
    # codec and CRC costs alone, for the record
    st, cmd = LowStateBuffer(), LowCmdBuffer()
    frame = bytes(st.encode())
    ts = []
    for _ in range(3000):
        t = time.perf_counter()
        st.update(frame).crc_ok()
        cmd.encode()
        ts.append(time.perf_counter() - t)
    print(f"codec decode+crc+encode+crc median {np.median(ts) * 1e6:.1f} us")
    fast, generic = results["fast"]["roundtrip"], results["generic"]["roundtrip"]
    print(f"targets: p99 <= 1000 us: {'met' if fast['p99_us'] <= 1000 else 'MISSED'}; >= 3x the baseline: "
          f"{'met' if generic['p99_us'] / fast['p99_us'] >= 3 else 'MISSED'}")
    print(f"dds_roundtrip_p99_us {fast['p99_us']:.1f} us ratio {generic['p99_us'] / fast['p99_us']:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
