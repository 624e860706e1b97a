"""``masq-deploy teleop --remote``: drive a robot from an operator's laptop over zenoh.

The keys are the robot's own (:mod:`masq_deploy.runtime.keyboard`); the velocity streams at ~20 Hz as the
heartbeat, and the operator's liveliness token tells the robot someone is there. Ctrl-C asks the robot to
sit and exits. Without a terminal, keys are read from standard input until it ends (for scripts).

Also the zenoh flags of ``run``/``dry-run`` (:func:`add_robot_link_arguments`, :func:`robot_link_from_args`).
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from masq_deploy.cli import command
from masq_deploy.remote.tls import add_tls_arguments, tls_from_args
from masq_deploy.runtime.keyboard import HELP, KeyboardThread, handle_key
from masq_deploy.runtime.operator import OperatorInput

#: Seconds to wait for the robot's liveliness token before saying it is not there.
_ROBOT_WAIT_S = 5.0


def _add_link_common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--robot-id",
        default="go2",
        metavar="ID",
        help="the robot's name on the zenoh network: keys masq/ID/... (default go2)",
    )
    p.add_argument(
        "--zenoh-credentials",
        type=Path,
        default=None,
        metavar="FILE",
        help="file of user:password lines for zenoh authentication (needed off loopback)",
    )
    add_tls_arguments(p)


def add_robot_link_arguments(p: argparse.ArgumentParser) -> None:
    """The robot side's zenoh flags (``run``, ``dry-run``); any of the first three turns the link on."""
    g = p.add_argument_group("zenoh operator link")
    g.add_argument(
        "--zenoh-listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="accept operators on ENDPOINT (repeatable; default tcp/127.0.0.1:7447 when the link is on)",
    )
    g.add_argument(
        "--zenoh-connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="connect to a zenoh router or peer at ENDPOINT (repeatable)",
    )
    g.add_argument(
        "--require-operator",
        action="store_true",
        help="take motion commands only while an operator's liveliness token is alive; "
        "sit down from POLICY when the last operator leaves",
    )
    g.add_argument(
        "--allow-remote-reset",
        action="store_true",
        help="take a reset of a latched fault from the zenoh link too (default: only from the robot's keyboard "
        "or wireless remote)",
    )
    g.add_argument(
        "--zenoh-grants",
        type=Path,
        default=None,
        metavar="FILE",
        help="TOML [grants] table of user = [robot ids]: zenoh access control lets each user (credentials user or "
        "certificate common name) watch and command only those robots",
    )
    _add_link_common(g)


def robot_link_from_args(args: argparse.Namespace, clock: Callable[[], float] = time.monotonic) -> Any:
    """The :class:`~masq_deploy.remote.robot.RobotLink` the flags ask for (not open yet), or None.

    ``clock`` is the control loop's: the operator's heartbeats and requests are timed on it.

    Raises:
        ConfigError: A malformed endpoint, one off loopback without authentication, a TLS file or the grants
            file missing or wrong.
    """
    if not (args.zenoh_listen or args.zenoh_connect or args.require_operator):
        return None
    # The link's modules load zenoh: imported by the verbs that open it, not by every start of the CLI.
    from masq_deploy.remote.link_config import LinkConfig
    from masq_deploy.remote.robot import RobotLink

    cfg = LinkConfig.for_robot(
        listen=args.zenoh_listen,
        connect=args.zenoh_connect,
        credentials=args.zenoh_credentials,
        tls=tls_from_args(args),
        grants=args.zenoh_grants,
    )
    # An unattended run (--auto) sets its velocity once; a streaming input would zero it after 0.5 s. A remote
    # twist that stops coming is taken back to zero by the link itself, --auto or not.
    op = OperatorInput(streaming=not args.auto, clock=clock)
    return RobotLink(
        cfg,
        robot_id=args.robot_id,
        operator=op,
        require_operator=args.require_operator,
        clock=clock,
        allow_remote_reset=args.allow_remote_reset,
    )


def _add_teleop(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--remote",
        required=True,
        metavar="ENDPOINT",
        help="the robot's (or router's) zenoh endpoint, e.g. tcp/192.168.123.20:7447",
    )
    _add_link_common(p)
    p.add_argument("--name", default=None, help="this operator's name in its liveliness token (default HOST-PID)")
    p.add_argument("--rate", type=_rate, default=20.0, help="velocity stream rate (Hz, 4 to 100, default 20)")


def _rate(text: str) -> float:
    try:
        hz = float(text)
    except ValueError:
        hz = float("nan")
    # Below 4 Hz the robot's 0.5 s heartbeat timeout would trip between two twists.
    if not 4.0 <= hz <= 100.0:
        raise argparse.ArgumentTypeError(f"expected 4 to 100 Hz, got {text!r}")
    return hz


class _StdinKeys:
    """Keys from a non-terminal standard input, one character each, until it ends."""

    def __init__(self, op: Any) -> None:
        self.op = op
        self.ended = threading.Event()
        self._thread = threading.Thread(target=self._run, name="stdin-keys", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        try:
            while True:
                key = sys.stdin.read(1)
                if not key:
                    return
                handle_key(self.op, key, time.monotonic())
        finally:
            self.ended.set()

    def stop(self) -> None:
        pass  # a blocked read cannot be interrupted; the thread is a daemon


def _status(robot_id: str, state: dict | None, alive: bool) -> str:
    if not alive:
        return f"{robot_id}: no robot link"
    if state is None:
        return f"{robot_id}: linked, no telemetry yet"
    cmd, vel = state["cmd"], state["vel"]

    def f(v: float | None) -> str:
        return "  n/a" if v is None else f"{v:+.2f}"

    return (
        f"{robot_id}: {state['mode']:<7} {state['gait'] or '-':<5} cmd vx {f(cmd[0])} vy {f(cmd[1])} "
        f"wz {f(cmd[2])} | est vx {f(vel[0])} vy {f(vel[1])}"
    )


@command("teleop", help="drive a robot from this computer over the zenoh link (keyboard)", add_arguments=_add_teleop)
def teleop(args: argparse.Namespace) -> int:
    """Open the link, forward keys and stream the velocity until Ctrl-C (or the end of piped input)."""
    # Loads zenoh (see robot_link_from_args).
    from masq_deploy.remote.link_config import LinkConfig
    from masq_deploy.remote.operator_link import OperatorLink, TelemetryListener, TeleopStreamer

    cfg = LinkConfig.for_operator(args.remote, credentials=args.zenoh_credentials, tls=tls_from_args(args))
    link = OperatorLink(cfg, robot_id=args.robot_id, name=args.name).open()
    latest: dict[str, Any] = {}
    interactive = KeyboardThread.available()
    op = OperatorInput()
    streamer = None
    keys: Any = None
    listener = None
    sit = False
    try:
        listener = TelemetryListener(link.session, robot_id=args.robot_id, on_state=lambda s: latest.update(state=s))
        print(f"masq-deploy teleop: operator {link.name} on {args.remote}, robot {args.robot_id}", flush=True)
        if not link.wait_for_robot(_ROBOT_WAIT_S):
            print(
                f"masq-deploy teleop: no robot holds masq/{args.robot_id}/robot yet (wrong --robot-id?); "
                "sending anyway",
                flush=True,
            )
        streamer = TeleopStreamer(link, op, rate_hz=args.rate).start()
        if interactive:
            print("keys:" + HELP, flush=True)
            keys = KeyboardThread(op)
        else:
            keys = _StdinKeys(op)
        keys.start()
        while interactive or not keys.ended.is_set():
            time.sleep(0.25)
            if interactive:
                line = _status(args.robot_id, latest.get("state"), link.robot_alive)
                print(f"\r{line:<100}", end="", flush=True)
    except KeyboardInterrupt:
        sit = True
    finally:
        if keys is not None:
            keys.stop()
        if streamer is not None:
            streamer.stop(sit=sit)
        if listener is not None:
            listener.close()
        sent = dict(link.sent)
        link.close()
    if interactive:
        print()
    print(f"masq-deploy teleop: {'asked the robot to sit; ' if sit else ''}sent {sent}", flush=True)
    return 0
