"""Fakes for seams in unit tests: a transport standing in for DDS, and prepared LowState frames."""

from __future__ import annotations

import numpy as np

from masq_deploy.drivers.go2.codec import LowCmdBuffer, LowStateBuffer


class FakeTransport:
    """Records what the driver sends and hands it prepared LowState frames."""

    description = "fake transport"

    def __init__(self) -> None:
        self.inbox: list[bytes] = []
        self.sent: list[LowCmdBuffer] = []
        self.others = 0
        self.released = False
        self.closed = 0

    def open(self) -> None:
        pass

    def take_lowstate(self) -> list[bytes]:
        frames, self.inbox = self.inbox, []
        return frames

    def write_lowcmd(self, frame) -> None:
        self.sent.append(LowCmdBuffer().update(bytes(frame)))

    def foreign_lowcmds(self, window_s: float) -> int:
        return self.others

    def release_sport_mode(self, timeout_s: float) -> list[str]:
        self.released = True
        return ["normal"]

    def close(self) -> None:
        self.closed += 1


def lowstate(q0: float = 0.1, tick: int = 7, corrupt: bool = False) -> bytes:
    buf = LowStateBuffer()
    buf.q[:12] = np.linspace(q0, q0 + 1.1, 12)
    buf.quaternion[:] = (1.0, 0.0, 0.0, 0.0)
    buf.foot_force[:] = (10, 20, 30, 40)
    buf.tick = tick
    frame = bytearray(buf.encode())
    if corrupt:
        frame[100] ^= 0xFF
    return bytes(frame)
