"""What a run prints: warnings and mode changes on the console, the limits' detail only in the run directory."""

from __future__ import annotations

import io
import logging

import numpy as np
import pytest

from masq_deploy.config import load_robot_config
from masq_deploy.drivers.base import RobotState
from masq_deploy.runtime.console import PROGRESS, STATUS, ConsoleHandler
from masq_deploy.safety.supervisor import Mode, Supervisor

ROBOT = load_robot_config("go2")


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _logger(handler: logging.Handler) -> logging.Logger:
    log = logging.getLogger(f"test.console.{id(handler)}")
    log.propagate = False
    log.setLevel(logging.INFO)
    log.addHandler(handler)
    return log


def test_the_console_shows_warnings_and_progress_and_leaves_detail_out() -> None:
    out = io.StringIO()
    log = _logger(ConsoleHandler(out))
    log.info("[STAND] rate_limit: target change limited per tick")
    log.info("mode PASSIVE -> STAND: auto", extra=PROGRESS)
    log.warning("[DAMPING] tilt: roll +0.90")
    log.info("POLICY  3.0 s", extra=STATUS)
    assert out.getvalue().splitlines() == [
        "mode PASSIVE -> STAND: auto",
        f"WARNING {log.name}: [DAMPING] tilt: roll +0.90",
    ]


def test_verbose_shows_every_record() -> None:
    out = io.StringIO()
    log = _logger(ConsoleHandler(out, verbose=True))
    log.info("[STAND] rate_limit: target change limited per tick")
    assert "rate_limit" in out.getvalue()


def test_on_a_terminal_the_status_line_is_redrawn_in_place_and_cleared_before_other_lines() -> None:
    out = _Terminal()
    handler = ConsoleHandler(out)
    log = _logger(handler)
    log.info("POLICY  1.0 s", extra=STATUS)
    log.info("POLICY  1.5 s", extra=STATUS)
    log.info("mode POLICY -> SIT: done", extra=PROGRESS)
    handler.end_status()
    assert out.getvalue() == "\r\033[KPOLICY  1.0 s\r\033[KPOLICY  1.5 s\r\033[Kmode POLICY -> SIT: done\n"


@pytest.mark.parametrize("kind", ["rate_limit", "joint_limit", "torque_limit", "overrun"])
def test_the_supervisor_logs_limits_and_overruns_at_info_and_faults_as_warnings(kind: str, caplog) -> None:
    sup = Supervisor(ROBOT)
    with caplog.at_level(logging.INFO, logger="masq_deploy.safety.supervisor"):
        sup.note(kind, "detail")
        sup.fault("tilt", "roll +0.90", np.zeros(12))
    levels = {r.getMessage(): r.levelno for r in caplog.records}
    assert levels[f"[PASSIVE] {kind}: detail"] == logging.INFO
    assert levels["[DAMPING] tilt: roll +0.90"] == logging.WARNING
    assert levels["mode PASSIVE -> DAMPING: tilt: roll +0.90"] == logging.INFO
    assert next(r for r in caplog.records if r.getMessage().startswith("mode ")).console == "progress"


def test_a_transition_event_carries_its_modes() -> None:
    seen = []
    sup = Supervisor(ROBOT, on_event=seen.append)
    state = RobotState()
    state.q[:] = ROBOT.joints.lying_pos
    sup.request("stand", "operator")
    sup.apply_requests(0.0, state)
    (ev,) = seen
    assert (ev.transition.frm, ev.transition.to, ev.transition.why) == (Mode.PASSIVE, Mode.STAND, "operator")
    assert ev.to_dict() == {"t": 0.0, "kind": "transition", "reason": "PASSIVE -> STAND: operator", "mode": "STAND",
                            "from": "PASSIVE", "to": "STAND", "why": "operator"}
