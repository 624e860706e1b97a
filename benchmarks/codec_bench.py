"""Time the Go2 LowCmd/LowState codec against cyclonedds-python's generic serializer.

Measures, per control tick, the fast pair (encode a LowCmd with its CRC + decode a LowState and check its
CRC) and the generic pair (``LowCmd_.serialize()`` + ``LowState_.deserialize()``, without any CRC, which
flatters the baseline), plus the CRC alone per message. The last line is the
headline: ``codec_pair_us <median> us ratio <generic median / fast median>``.

Run: ``python benchmarks/codec_bench.py [--iters N]``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np

from masq_deploy.drivers.go2.codec import LowCmdBuffer, LowStateBuffer, LowStateView, encode_lowstate
from masq_deploy.drivers.go2.crc import lowcmd_crc, lowstate_crc
from masq_deploy.drivers.go2.msgs import LowCmd_, LowState_


def _time(fn: Callable[[], object], iters: int, warmup: int = 50) -> np.ndarray:
    """Wall time of each of ``iters`` calls, in microseconds."""
    for _ in range(warmup):
        fn()
    out = np.empty(iters)
    clock = time.perf_counter_ns
    for i in range(iters):
        t0 = clock()
        fn()
        out[i] = clock() - t0
    return out / 1e3


def _row(name: str, samples_us: np.ndarray) -> None:
    med, p99 = np.median(samples_us), np.percentile(samples_us, 99)
    print(f"{name:<40s} median {med:8.2f} us   p99 {p99:8.2f} us   n={samples_us.size}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iters", type=int, default=5000, help="timed iterations of each fast case")
    parser.add_argument("--generic-iters", type=int, default=300, help="timed iterations of the generic pair")
    args = parser.parse_args()

    rng = np.random.default_rng(0)
    cmd = LowCmdBuffer()
    cmd.set_low_level_header()
    cmd.mode[:12] = 1
    cmd.q[:] = rng.normal(size=20)
    cmd.kp[:12], cmd.kd[:12] = 20.0, 0.5

    state_src = LowStateBuffer()
    state_src.q[:] = rng.normal(size=20)
    state_src.quaternion[:] = (1.0, 0.0, 0.0, 0.0)
    state_src.tick = 123456
    state_bytes = bytes(state_src.encode())
    state = LowStateView()

    generic_cmd = cmd.to_idl()
    generic_state_bytes = encode_lowstate(state_src.to_idl())
    assert generic_state_bytes == state_bytes

    def fast_pair() -> bool:
        cmd.encode()
        return state.update(state_bytes).crc_ok()

    def generic_pair() -> bool:
        generic_cmd.serialize()
        return LowState_.deserialize(generic_state_bytes).crc != 0

    assert fast_pair()
    assert LowCmd_.deserialize(bytes(cmd.encode())) == cmd.to_idl()

    cmd_c, state_c = cmd.c_bytes(), state_src.c_bytes()
    fast = _time(fast_pair, args.iters)
    generic = _time(generic_pair, args.generic_iters, warmup=10)
    _row("fast encode LowCmd (with CRC)", _time(cmd.encode, args.iters))
    _row("fast decode LowState", _time(lambda: state.update(state_bytes), args.iters))
    _row("fast LowState crc_ok", _time(state.crc_ok, args.iters))
    _row("CRC LowCmd (lowcmd_crc, 202 words)", _time(lambda: lowcmd_crc(cmd_c), args.iters))
    _row("CRC LowState (lowstate_crc, 294 words)", _time(lambda: lowstate_crc(state_c), args.iters))
    _row("generic serialize + deserialize (baseline)", generic)
    _row("fast pair (encode + decode + crc_ok)", fast)
    ratio = np.median(generic) / np.median(fast)
    print(f"codec_pair_us {np.median(fast):.1f} us ratio {ratio:.1f}")


if __name__ == "__main__":
    main()
