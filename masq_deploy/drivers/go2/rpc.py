"""Unitree's request/response RPC over DDS (``rt/api/<service>/request`` and ``.../response``).

The robot's services (motion_switcher, sport, ...) answer ``unitree_api::msg::dds_::Request_`` samples
with ``Response_`` samples that echo the request's identity. Every client of a service shares one
response topic, so a client keeps only the answers whose identity id is one of its own.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import threading
import time
from collections.abc import Callable

from cyclonedds.core import InstanceState, Qos, ReadCondition, SampleState, ViewState, WaitSet
from cyclonedds.domain import DomainParticipant
from cyclonedds.pub import DataWriter
from cyclonedds.qos import Policy
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration

from masq_deploy.drivers.go2.msgs import Request_, RequestHeader_, RequestIdentity_, Response_
from masq_deploy.errors import DriverError

#: Reliable writers match both reliable and best-effort readers; a best-effort reader matches both writers.
WRITER_QOS = Qos(Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.History.KeepLast(10))
READER_QOS = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(10))

#: motion_switcher API (version "1.0.0.1").
MOTION_SWITCHER = "motion_switcher"
API_CHECK_MODE, API_SELECT_MODE, API_RELEASE_MODE = 1001, 1002, 1003
#: sport service API.
SPORT = "sport"
API_SPORT_DAMP, API_SPORT_STAND_UP, API_SPORT_STAND_DOWN = 1001, 1004, 1005

_ANY = SampleState.Any | ViewState.Any | InstanceState.Any
_ids = itertools.count(time.time_ns() // 1000)


class RpcError(DriverError):
    """An RPC call got no answer in time, or the service answered with an error code."""


@dataclasses.dataclass(frozen=True)
class RpcResult:
    """A service's answer: status code (0 is success) and its JSON data."""

    code: int
    data: str

    def json(self) -> dict:
        """The data parsed as a JSON object ({} when empty)."""
        if not self.data:
            return {}
        value = json.loads(self.data)
        return value if isinstance(value, dict) else {"value": value}


def request_topic(service: str) -> str:
    """The DDS topic a service reads requests from."""
    return f"rt/api/{service}/request"


def response_topic(service: str) -> str:
    """The DDS topic a service answers on."""
    return f"rt/api/{service}/response"


class RpcClient:
    """Calls one service. Not thread-safe: use one client per thread."""

    #: Seconds between repeats of an unanswered request.
    RESEND_S = 0.2

    def __init__(self, participant: DomainParticipant, service: str, *, timeout_s: float = 1.0) -> None:
        self.service = service
        self.timeout_s = timeout_s
        self._writer = DataWriter(participant, Topic(participant, request_topic(service), Request_), qos=WRITER_QOS)
        self._reader = DataReader(participant, Topic(participant, response_topic(service), Response_), qos=READER_QOS)
        self._cond = ReadCondition(self._reader, _ANY)
        self._waitset = WaitSet(participant)
        self._waitset.attach(self._cond)

    def wait_for_service(self, timeout_s: float) -> bool:
        """Wait until a service reads our requests (discovery can take a moment)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._writer.get_publication_matched_status().current_count > 0:
                return True
            time.sleep(0.01)
        return False

    def call(self, api_id: int, parameter: dict | str = "", *, timeout_s: float | None = None) -> RpcResult:
        """Send one request and wait for its answer.

        Args:
            api_id: The service's API number.
            parameter: JSON parameters (a dict is encoded).
            timeout_s: Seconds to wait; defaults to the client's timeout.

        Returns:
            The answer.
        """
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout_s
        if not self.wait_for_service(timeout_s):
            raise RpcError(
                f"RPC {self.service} api {api_id}: no server reads {request_topic(self.service)} "
                f"(is the robot on, on this interface and domain?)"
            )
        req_id = next(_ids)
        text = parameter if isinstance(parameter, str) else json.dumps(parameter)
        request = Request_(header=RequestHeader_(identity=RequestIdentity_(id=req_id, api_id=api_id)), parameter=text)
        resend_at = 0.0
        while True:
            now = time.monotonic()
            left = deadline - now
            if left <= 0:
                raise RpcError(
                    f"RPC {self.service} api {api_id}: no answer within {timeout_s:.1f} s on "
                    f"{response_topic(self.service)}"
                )
            if now >= resend_at:
                # Responses travel best-effort (to match any server's writer): ask again rather than wait
                # out the whole timeout for one lost sample. The same id makes a repeat harmless.
                self._writer.write(request)
                resend_at = now + self.RESEND_S
            self._waitset.wait(duration(seconds=min(left, 0.05)))
            for resp in self._reader.take(N=16, condition=self._cond):
                # Dispose/unregister notifications arrive as samples without data.
                if isinstance(resp, Response_) and resp.header.identity.id == req_id:
                    return RpcResult(code=resp.header.status.code, data=resp.data)


#: A handler gets the request's JSON parameter and returns (status code, JSON data).
Handler = Callable[[str], tuple[int, str]]


class RpcServer:
    """Serves one service from a background thread until :meth:`close`."""

    #: Status code for an API number the service does not know.
    UNKNOWN_API = 3104
    #: Status code for a request whose handler raised.
    HANDLER_ERROR = 3102

    def __init__(self, participant: DomainParticipant, service: str, handlers: dict[int, Handler]) -> None:
        self.service = service
        self.handlers = handlers
        self.calls: list[int] = []
        self._reader = DataReader(participant, Topic(participant, request_topic(service), Request_), qos=READER_QOS)
        self._writer = DataWriter(participant, Topic(participant, response_topic(service), Response_), qos=WRITER_QOS)
        self._cond = ReadCondition(self._reader, _ANY)
        self._waitset = WaitSet(participant)
        self._waitset.attach(self._cond)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name=f"rpc-{service}", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            self._waitset.wait(duration(milliseconds=50))
            for req in self._reader.take(N=16, condition=self._cond):
                if not isinstance(req, Request_):
                    continue
                identity = req.header.identity
                handler = self.handlers.get(identity.api_id)
                try:
                    code, data = handler(req.parameter) if handler else (self.UNKNOWN_API, "")
                except Exception as exc:  # a bad request must not stop the service
                    code, data = self.HANDLER_ERROR, json.dumps({"error": str(exc)})
                self.calls.append(identity.api_id)
                if not req.header.policy.noreply:
                    resp = Response_()
                    resp.header.identity = RequestIdentity_(id=identity.id, api_id=identity.api_id)
                    resp.header.status.code = code
                    resp.data = data
                    self._writer.write(resp)

    def close(self) -> None:
        """Stop serving; joins the thread."""
        self._stop.set()
        self._thread.join(timeout=1.0)


class MotionSwitcherClient:
    """The robot's motion_switcher service: who owns the motors (sport mode, or nobody)."""

    def __init__(
        self, participant: DomainParticipant, *, timeout_s: float = 1.0, service: str = MOTION_SWITCHER
    ) -> None:
        self._rpc = RpcClient(participant, service, timeout_s=timeout_s)

    def check_mode(self) -> str:
        """The name of the active motion mode; "" when released."""
        result = self._rpc.call(API_CHECK_MODE)
        if result.code != 0:
            raise RpcError(f"motion_switcher CheckMode failed with code {result.code}")
        return str(result.json().get("name", ""))

    def release_mode(self) -> None:
        """Ask the active mode to let go of the motors."""
        result = self._rpc.call(API_RELEASE_MODE)
        if result.code != 0:
            raise RpcError(f"motion_switcher ReleaseMode failed with code {result.code}")

    def ensure_released(self, *, timeout_s: float = 10.0, poll_s: float = 0.5) -> list[str]:
        """Release sport mode and wait until CheckMode reports no active mode.

        Returns:
            The modes seen before release (empty when the robot was already released).
        """
        seen: list[str] = []
        deadline = time.monotonic() + timeout_s
        while True:
            name = self.check_mode()
            if not name:
                return seen
            if not seen or seen[-1] != name:
                seen.append(name)
            if time.monotonic() > deadline:
                raise RpcError(
                    f"motion_switcher still reports mode {name!r} after {timeout_s:.0f} s of ReleaseMode; "
                    "stop the sport service (app or remote) and retry"
                )
            self.release_mode()
            time.sleep(poll_s)
