"""Keyboard control in the terminal.

Keys::

    1  stand            2  walk (policy)     3  sit
    space  damping (e-stop)                  r  reset after damping
    w / s  forward / backward velocity       a / d  left / right velocity
    q / e  turn left / right                 x  zero velocity
    t  trot    p  pace    b  bound    j  pronk
    Ctrl-C  sit, then exit (twice: damping, then exit)
"""

from __future__ import annotations

import contextlib
import os
import select
import sys
import termios
import threading
import time
import tty
from collections.abc import Callable

from masq_deploy.runtime.operator import OperatorInput

HELP = __doc__.split("Keys::", 1)[1].rstrip()

#: Velocity step per key press (m/s, m/s, rad/s).
STEP = (0.1, 0.05, 0.1)


def handle_key(op: OperatorInput, key: str, now: float) -> bool:
    """Apply one key press; returns False for a key that means nothing."""
    actions = {"1": "stand", "2": "policy", "3": "sit", "r": "reset"}
    gaits = {"t": "trot", "p": "pace", "b": "bound", "j": "pronk"}
    nudges = {
        "w": (STEP[0], 0, 0),
        "s": (-STEP[0], 0, 0),
        "a": (0, STEP[1], 0),
        "d": (0, -STEP[1], 0),
        "q": (0, 0, STEP[2]),
        "e": (0, 0, -STEP[2]),
    }
    if key == " ":
        op.estop("keyboard space (e-stop)")
    elif key in actions:
        op.request(actions[key], f"keyboard {key}", now=now)
    elif key in gaits:
        op.set_gait(gaits[key])
    elif key in nudges:
        op.nudge(*nudges[key], now=now)
    elif key == "x":
        op.set_velocity(0.0, 0.0, 0.0, now=now)
    else:
        return False
    return True


class KeyboardThread:
    """Reads single key presses from a terminal in cbreak mode and applies them; restores the terminal."""

    def __init__(self, op: OperatorInput, clock: Callable[[], float] = time.monotonic) -> None:
        self.op = op
        #: The control loop's clock: key presses are timed on it.
        self.clock = clock
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="keyboard", daemon=True)

    @staticmethod
    def available() -> bool:
        """True when stdin is an interactive terminal."""
        return sys.stdin.isatty()

    def start(self) -> None:
        """Start reading keys."""
        self._thread.start()

    def _run(self) -> None:
        fd = sys.stdin.fileno()
        old = termios.tcgetattr(fd)
        try:
            tty.setcbreak(fd)
            while not self._stop.is_set():
                ready, _, _ = select.select([fd], [], [], 0.1)
                if ready:
                    key = os.read(fd, 1).decode(errors="ignore")
                    handle_key(self.op, key, self.clock())
        finally:
            with contextlib.suppress(termios.error):
                termios.tcsetattr(fd, termios.TCSADRAIN, old)

    def stop(self) -> None:
        """Stop reading and restore the terminal."""
        self._stop.set()
        self._thread.join(timeout=1.0)
