"""Key expressions and messages of the operator link, version 1.

Every message is a UTF-8 JSON object with ``"v": 1`` and exactly the fields of its key's schema. A
receiver validates before it acts: a message that fails is dropped and counted under a reason (see
:data:`REASONS`), never half-applied.

Keys, under ``masq/<robot_id>/``::

    telemetry/state    robot -> operators, ~50 Hz   {v, t, tick, mode, gait, vel[3], cmd[3],
                                                     contact[4], stance[4], force[4], rpy[3]}
    telemetry/event    robot -> operators           {v, t, kind, reason, mode}
    telemetry/summary  robot -> operators, at close {v, summary{...}, link{...}}
    cmd/twist          operator -> robot, ~20 Hz    {v, vx, vy, wz, sid, seq}   (m/s, m/s, rad/s)
    cmd/gait           operator -> robot            {v, name, sid, seq}         a gait of the policy's table
    cmd/mode           operator -> robot            {v, action, sid, seq}       stand|policy|sit|damping|reset
    cmd/estop          operator -> robot            {v, reason?, sid, seq, mode_seq?}
    robot              liveliness token of the robot's link
    operator/<name>    liveliness token of each operator

Leg arrays are in SDK leg order (FR, FL, RR, RL); ``vel`` is the estimated body velocity (m/s, body
frame), ``cmd`` the velocity command the policy sees (vx, vy, wz), ``contact`` the measured and
``stance`` the gait schedule's expected contacts (0/1), ``force`` the foot force readings and ``rpy``
roll, pitch and yaw from the IMU (rad). A number the robot cannot give (NaN in the state) travels as null.

Every command carries ``sid``, the sending session's random id (16 hex digits, new each time an operator
opens its link), and ``seq``, that session's count of messages on this key (1, 2, 3, ...). The robot acts
on a (sid, key, seq) only when seq is above the last one it took from that session on that key
(:class:`ReplayGuard`), so a captured command played back is dropped. Numbering per key, not per session:
the keys travel at different priorities and may overtake one another. For the same reason an e-stop carries
``mode_seq``, the seq of the last ``cmd/mode`` its session sent before it: a mode request of that session
numbered up to it that arrives after the e-stop was overtaken by it, and is dropped (``estopped``).
"""

from __future__ import annotations

import collections
import dataclasses
import json
import math
import re
import secrets
from typing import Any

from masq_deploy.errors import ConfigError
from masq_deploy.runtime.operator import ACTIONS

#: The message format version this code writes and accepts.
VERSION = 1

#: Largest payload accepted (bytes): a command is a few dozen, a state message a few hundred, the summary
#: at the end of a run a few kilobytes.
MAX_PAYLOAD = {"cmd": 4096, "telemetry": 262144}

#: Any velocity component beyond this (m/s or rad/s) is not a command but a bug or an attack: dropped.
#: Plausible values are clipped to :class:`VelocityLimits` instead.
MAX_ABS_VELOCITY = 10.0

#: Gaits accepted before a policy's own table is known.
DEFAULT_GAITS = ("trot", "pace", "bound", "pronk")

#: Why a message was dropped.
REASONS = (
    "too_large",  # payload over MAX_PAYLOAD
    "bad_json",  # not UTF-8 JSON
    "not_object",  # JSON, but not an object
    "bad_version",  # "v" missing or not VERSION
    "unknown_key",  # no schema for this key
    "unknown_field",  # a field the schema does not have
    "missing_field",  # a required field absent
    "bad_type",  # a field of the wrong type (true is not a number)
    "not_finite",  # NaN or infinity
    "out_of_range",  # a number beyond its bound, or a string too long
    "unknown_gait",  # not in the policy's gait table
    "unknown_action",  # not one of ACTIONS
    "no_operator",  # a motion command while no operator holds a liveliness token (see RobotLink)
    "delete",  # a DELETE sample where only PUT means something
    "rate_limited",  # over its key's rate (a token bucket per key, judged before the payload is read)
    "replayed",  # a (sid, seq) at or below the last one taken from that session on that key
    "remote_reset",  # cmd/mode reset while the robot takes resets only from local inputs (--allow-remote-reset)
    "estopped",  # a cmd/mode its session sent before an e-stop that overtook it on the way
)

#: Largest ``seq`` (JSON numbers are exact up to 2**53).
MAX_SEQ = 2**53

#: Sessions whose last seq :class:`ReplayGuard` keeps (the least recently heard is forgotten first).
MAX_SESSIONS = 256

_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


class InvalidMessageError(ValueError):
    """A message failed validation; ``reason`` is one of :data:`REASONS`."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def check_name(text: str, what: str) -> str:
    """Check a robot id or operator name: one key-expression chunk of letters, digits, ``_`` and ``-``.

    Raises:
        ConfigError: It would not make one chunk (``/``, ``*``, ``$`` and the like).
    """
    if not _NAME.match(text):
        raise ConfigError(f"{what} {text!r}: use 1 to 64 letters, digits, '_' or '-'")
    return text


@dataclasses.dataclass(frozen=True)
class Keys:
    """The key expressions of one robot."""

    robot_id: str

    def __post_init__(self) -> None:
        check_name(self.robot_id, "robot id")

    @property
    def prefix(self) -> str:
        """``masq/<robot_id>``."""
        return f"masq/{self.robot_id}"

    def key(self, name: str) -> str:
        """``masq/<robot_id>/<name>``, e.g. ``key("cmd/twist")``."""
        return f"{self.prefix}/{name}"

    @property
    def telemetry(self) -> str:
        """Every telemetry key."""
        return self.key("telemetry/**")

    @property
    def commands(self) -> str:
        """Every command key."""
        return self.key("cmd/**")

    @property
    def robot_token(self) -> str:
        """The robot link's liveliness token."""
        return self.key("robot")

    def operator_token(self, name: str) -> str:
        """One operator's liveliness token."""
        return self.key(f"operator/{check_name(name, 'operator name')}")

    @property
    def operators(self) -> str:
        """Every operator token."""
        return self.key("operator/*")

    def suffix(self, key_expr: str) -> str:
        """The part of a key after ``masq/<robot_id>/``."""
        head = self.prefix + "/"
        return key_expr[len(head) :] if key_expr.startswith(head) else key_expr


@dataclasses.dataclass(frozen=True)
class VelocityLimits:
    """Bounds a remote velocity command is clipped to (m/s, m/s, rad/s), symmetric around zero."""

    vx: float = 1.0
    vy: float = 0.5
    wz: float = 1.5

    def clip(self, vx: float, vy: float, wz: float) -> tuple[float, float, float]:
        """The command inside the limits."""
        return (
            min(max(vx, -self.vx), self.vx),
            min(max(vy, -self.vy), self.vy),
            min(max(wz, -self.wz), self.wz),
        )

    @classmethod
    def from_contract(cls, contract: Any, fallback: VelocityLimits | None = None) -> VelocityLimits:
        """The largest symmetric bounds inside the policy's command ranges (a name it lacks keeps ``fallback``)."""
        fb = fallback or cls()
        spec = contract.commands
        ranges = dict(zip(spec.names, zip(spec.min, spec.max, strict=True), strict=True))

        def bound(name: str, default: float) -> float:
            if name not in ranges:
                return default
            lo, hi = ranges[name]
            return max(0.0, min(-lo, hi)) if lo < 0 < hi else 0.0

        return cls(vx=bound("lin_vel_x", fb.vx), vy=bound("lin_vel_y", fb.vy), wz=bound("ang_vel_yaw", fb.wz))


@dataclasses.dataclass(frozen=True)
class Field:
    """One field of a schema.

    Attributes:
        kind: ``number``, ``int``, ``string``, ``numbers`` (a list of numbers) or ``object``.
        required: Whether a message without it is dropped.
        bound: For numbers, the largest magnitude; for strings, the longest length.
        length: For lists, the exact length.
        nullable: Whether null stands for a number the sender did not have (telemetry only).
        minimum: For ints, the smallest value; for strings, the shortest length.
    """

    kind: str
    required: bool = True
    bound: float | None = None
    length: int | None = None
    nullable: bool = False
    minimum: int | None = None


_V = MAX_ABS_VELOCITY
_TEXT = Field("string", bound=500)
#: The fields every command carries against replay.
_SEQUENCED = {"sid": Field("string", bound=32, minimum=8), "seq": Field("int", bound=MAX_SEQ, minimum=1)}
#: key suffix -> field name -> Field.
SCHEMAS: dict[str, dict[str, Field]] = {
    "cmd/twist": {
        "vx": Field("number", bound=_V),
        "vy": Field("number", bound=_V),
        "wz": Field("number", bound=_V),
        **_SEQUENCED,
    },
    "cmd/gait": {"name": Field("string", bound=32), **_SEQUENCED},
    "cmd/mode": {"action": Field("string", bound=16), **_SEQUENCED},
    "cmd/estop": {
        "reason": Field("string", required=False, bound=200),
        **_SEQUENCED,
        "mode_seq": Field("int", required=False, bound=MAX_SEQ, minimum=0),
    },
    "telemetry/state": {
        "t": Field("number"),
        "tick": Field("int"),
        "mode": Field("string", bound=16),
        "gait": Field("string", bound=32),
        "vel": Field("numbers", length=3, nullable=True),
        "cmd": Field("numbers", length=3, nullable=True),
        "contact": Field("numbers", length=4, nullable=True),
        "stance": Field("numbers", length=4, nullable=True),
        "force": Field("numbers", length=4, nullable=True),
        "rpy": Field("numbers", length=3, nullable=True),
    },
    "telemetry/event": {
        "t": Field("number"),
        "kind": Field("string", bound=64),
        "reason": _TEXT,
        "mode": Field("string", bound=16),
    },
    "telemetry/summary": {"summary": Field("object"), "link": Field("object", required=False)},
}


def _reject_constant(name: str) -> float:
    raise InvalidMessageError("not_finite", name)


def _check_number(value: Any, f: Field, name: str) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InvalidMessageError("bad_type", f"{name} must be a number")
    try:
        finite = math.isfinite(value)  # 1e999 parses as infinity
    except OverflowError:  # an integer too large for a float
        raise InvalidMessageError("out_of_range", f"{name} is too large") from None
    if not finite:
        raise InvalidMessageError("not_finite", name)
    if f.bound is not None and abs(value) > f.bound:
        raise InvalidMessageError("out_of_range", f"|{name}| > {f.bound}")


def _check_field(value: Any, f: Field, name: str) -> None:
    if f.kind == "number":
        _check_number(value, f, name)
    elif f.kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise InvalidMessageError("bad_type", f"{name} must be an integer")
        if (f.bound is not None and value > f.bound) or (f.minimum is not None and value < f.minimum):
            raise InvalidMessageError("out_of_range", f"{name} outside [{f.minimum}, {f.bound}]")
    elif f.kind == "string":
        if not isinstance(value, str):
            raise InvalidMessageError("bad_type", f"{name} must be a string")
        if f.bound is not None and len(value) > f.bound:
            raise InvalidMessageError("out_of_range", f"{name} longer than {int(f.bound)} characters")
        if f.minimum is not None and len(value) < f.minimum:
            raise InvalidMessageError("out_of_range", f"{name} shorter than {f.minimum} characters")
    elif f.kind == "numbers":
        if not isinstance(value, list) or (f.length is not None and len(value) != f.length):
            raise InvalidMessageError("bad_type", f"{name} must be a list of {f.length} numbers")
        for i, item in enumerate(value):
            if item is None and f.nullable:
                continue
            _check_number(item, f, f"{name}[{i}]")
    elif f.kind == "object":
        if not isinstance(value, dict):
            raise InvalidMessageError("bad_type", f"{name} must be an object")


def decode(suffix: str, payload: bytes) -> dict:
    """Parse and validate one message.

    Args:
        suffix: The key after ``masq/<robot_id>/``, e.g. ``cmd/twist``.
        payload: The sample's bytes.

    Returns:
        The message's fields, without ``v``.

    Raises:
        InvalidMessageError: With the reason it is dropped.
    """
    schema = SCHEMAS.get(suffix)
    if schema is None:
        raise InvalidMessageError("unknown_key", suffix)
    if len(payload) > MAX_PAYLOAD[suffix.split("/", 1)[0]]:
        raise InvalidMessageError("too_large", f"{len(payload)} bytes")
    try:
        msg = json.loads(payload.decode("utf-8"), parse_constant=_reject_constant)
    except InvalidMessageError:
        raise
    except (ValueError, RecursionError) as exc:  # also: bad UTF-8, an integer of thousands of digits
        raise InvalidMessageError("bad_json", str(exc)[:200]) from None
    if not isinstance(msg, dict):
        raise InvalidMessageError("not_object")
    version = msg.pop("v", None)
    if isinstance(version, bool) or version != VERSION:
        raise InvalidMessageError("bad_version", f"v={version!r}, expected {VERSION}")
    extra = sorted(set(msg) - set(schema))
    if extra:
        raise InvalidMessageError("unknown_field", ", ".join(extra))
    for name, f in schema.items():
        if name not in msg:
            if f.required:
                raise InvalidMessageError("missing_field", name)
            continue
        _check_field(msg[name], f, name)
    return msg


def decode_command(suffix: str, payload: bytes, *, gaits: tuple[str, ...] | frozenset[str]) -> dict:
    """:func:`decode` for ``cmd/*``, plus what only the robot can judge: the gait and the action.

    Raises:
        InvalidMessageError: With the reason it is dropped.
    """
    if not suffix.startswith("cmd/"):
        raise InvalidMessageError("unknown_key", suffix)
    msg = decode(suffix, payload)
    if suffix == "cmd/gait" and msg["name"] not in gaits:
        raise InvalidMessageError("unknown_gait", msg["name"])
    if suffix == "cmd/mode" and msg["action"] not in ACTIONS:
        raise InvalidMessageError("unknown_action", msg["action"])
    return msg


def new_session_id() -> str:
    """A random session id for ``sid``: 16 hex digits."""
    return secrets.token_hex(8)


class ReplayGuard:
    """The newest ``seq`` taken per (session, key): what is at or below it is a replay (or a late duplicate).

    Used by one thread at a time (the robot has one per key). Remembers :data:`MAX_SESSIONS` (session, key)
    pairs, forgetting the one heard from least recently; a forgotten session's old messages would pass again,
    so the robot's defence against a capture replayed across its runs is the link's encryption (TLS), not this.
    """

    def __init__(self, max_sessions: int = MAX_SESSIONS) -> None:
        self.max_sessions = max_sessions
        self._last: collections.OrderedDict[tuple[str, str], int] = collections.OrderedDict()

    def check(self, suffix: str, msg: dict) -> int:
        """Take ``msg`` (a decoded command of key ``suffix``) or refuse it.

        Returns:
            How many numbers it skipped since the last one taken from its session on this key: messages that
            never got here (shed by a bounded buffer, refused by a rate limit, or lost on the way).

        Raises:
            InvalidMessageError: ``replayed``: its seq is not above the last taken from its session on this key.
        """
        key = (msg["sid"], suffix)
        seq = msg["seq"]
        last = self._last.get(key, 0)
        if seq <= last:
            raise InvalidMessageError("replayed", f"session {msg['sid']} seq {seq} <= {last}")
        self._last[key] = seq
        self._last.move_to_end(key)
        while len(self._last) > self.max_sessions:
            self._last.popitem(last=False)
        return seq - last - 1


def _finite_or_none(x: Any) -> float | None:
    v = float(x)
    return round(v, 5) if math.isfinite(v) else None


def numbers(values: Any) -> list[float | None]:
    """A vector as the telemetry sends it: rounded, with null for NaN and infinity."""
    return [_finite_or_none(v) for v in values]


def _plain(obj: Any) -> Any:
    """Numpy scalars and arrays, paths and the like, as JSON has them."""
    if hasattr(obj, "tolist"):
        return _finite_floats(obj.tolist())
    return str(obj)


def _finite_floats(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _finite_floats(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite_floats(v) for v in obj]
    return obj


def encode(suffix: str, **fields: Any) -> bytes:
    """One message as bytes: ``{"v": VERSION, **fields}``, compact JSON, never NaN.

    Raises:
        InvalidMessageError: The fields do not match the schema of ``suffix`` (a bug on the sending side).
    """
    body = json.dumps(
        {"v": VERSION, **_finite_floats(fields)}, separators=(",", ":"), default=_plain, allow_nan=False
    ).encode()
    if suffix in SCHEMAS and suffix != "telemetry/summary":
        decode(suffix, body)  # what we send must pass our own checks
    return body
