"""A second process that listens to a robot's telemetry and prints each message as a JSON line.

Usage: ``python telemetry_probe.py ENDPOINT ROBOT_ID``. Prints ``ready`` once the robot's token is seen,
then ``{"key": ..., "msg": ...}`` per message, and exits 0 after the summary (2 after 20 s without one).
"""

from __future__ import annotations

import json
import sys
import threading

from masq_deploy.remote.link_config import LinkConfig, open_session
from masq_deploy.remote.operator_link import TelemetryListener


def main() -> int:
    endpoint, robot_id = sys.argv[1], sys.argv[2]
    # Printing from zenoh's threads: one line at a time.
    lock = threading.Lock()

    def out(key: str):
        def emit(msg: dict) -> None:
            with lock:
                print(json.dumps({"key": key, "msg": msg}), flush=True)

        return emit

    # A plain session, not an OperatorLink: a watcher holds no operator token, so it cannot keep a robot
    # going that its operator has left.
    session = open_session(LinkConfig.for_operator(endpoint))
    robot_seen = threading.Event()
    try:
        listener = TelemetryListener(
            session, robot_id=robot_id, on_state=out("state"), on_event=out("event"), on_summary=out("summary")
        )
        watch = session.liveliness().declare_subscriber(
            f"masq/{robot_id}/robot", lambda _s: robot_seen.set(), history=True
        )
        if not robot_seen.wait(10.0):
            print("no robot", flush=True)
            return 3
        print("ready", flush=True)
        done = listener.finished.wait(20.0)
        with lock:
            print(json.dumps({"key": "dropped", "msg": dict(listener.dropped)}), flush=True)
        watch.undeclare()
        return 0 if done else 2
    finally:
        session.close()


if __name__ == "__main__":
    sys.exit(main())
