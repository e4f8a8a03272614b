"""The control socket's protocol: one JSON object per line each way.

Requests (``"id"`` is optional and echoed in the reply)::

    {"cmd": "status"}
    {"cmd": "enable"}            {"cmd": "disable"}
    {"cmd": "gait", "speed_kph": 1.0, "cycles": 3}
    {"cmd": "jog", "target_deg": 30.0, "speed_dps": 20.0}     (speed_dps optional)
    {"cmd": "stop"}              {"cmd": "reset"}
    {"cmd": "keepalive"}         (the motion's lease; answered with the status)

A gait or jog belongs to the connection that asked for it: it holds a lease, renewed by
each request it sends, which must come at least every LEASE_S (keepalive when it has
nothing else to ask); a lapse or a closed connection brings the motion to the ``stop``
run-out. ``"detach": true`` on gait or jog asks for none (scripted use; logged).

Replies: ``{"ok": true, ...}`` or ``{"ok": false, "error": "<kind>", "message": "<text>"}``.
:func:`parse_request` checks everything that does not depend on the daemon's state. The
state is checked against the commands table (kneectl/daemon/layout.py ``ALLOWED_IN``)
twice: by the daemon before it hands the command over, naming the states it is allowed in,
and by the cycle when it takes it (the only one that knows the state for sure); either
refuses with ``"error": "state"``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

from kneectl.config import Config

__all__ = ["LEASE_S", "MAX_LINE_BYTES", "QUERIES", "ProtocolError", "Request", "parse_request"]

MAX_LINE_BYTES = 4096
LEASE_S = 0.2  # BRIEF §4: a motion's client silent this long has let go of it
QUERIES = ("status", "keepalive")  # answered by the daemon; no command for the cycle

COMMANDS: dict[str, dict[str, tuple[type, bool]]] = {
    # command -> field -> (type, required)
    "status": {},
    "keepalive": {},
    "enable": {},
    "disable": {},
    "stop": {},
    "reset": {},
    "gait": {"speed_kph": (float, True), "cycles": (int, True), "detach": (bool, False)},
    "jog": {"target_deg": (float, True), "speed_dps": (float, False), "detach": (bool, False)},
}


class ProtocolError(Exception):
    """A request that cannot be carried out; ``kind`` is the reply's ``error``."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind
        self.message = message


@dataclass(frozen=True, slots=True)
class Request:
    cmd: str
    args: dict[str, float | int]
    id: Any = None


def _reject_constant(name: str) -> float:
    raise ProtocolError("bad_json", f"{name} is not a number JSON allows")


def _number(cmd: str, name: str, value: Any, kind: type) -> float | int:
    if kind is bool:
        if not isinstance(value, bool):
            raise ProtocolError(
                "bad_type", f"{cmd}: {name} must be true or false, got {json.dumps(value)}"
            )
        return value
    if isinstance(value, bool) or not isinstance(value, int | float):
        word = "a whole number" if kind is int else "a number"
        raise ProtocolError("bad_type", f"{cmd}: {name} must be {word}, got {json.dumps(value)}")
    if kind is int:
        if isinstance(value, float):
            if not value.is_integer():
                raise ProtocolError(
                    "bad_type", f"{cmd}: {name} must be a whole number, got {value}"
                )
            value = int(value)
        return int(value)
    if not math.isfinite(value):
        raise ProtocolError("bad_value", f"{cmd}: {name} must be finite")
    return float(value)


def parse_request(line: bytes, cfg: Config) -> Request:
    """Parse and check one request line (without its newline)."""
    if len(line) > MAX_LINE_BYTES:
        raise ProtocolError("too_long", f"request longer than {MAX_LINE_BYTES} bytes")
    try:
        text = line.decode("utf-8")
    except UnicodeDecodeError:
        raise ProtocolError("bad_encoding", "request is not UTF-8") from None
    if not text.strip():
        raise ProtocolError("empty", "empty request")
    try:
        obj = json.loads(text, parse_constant=_reject_constant)
    except ProtocolError:
        raise
    except (ValueError, RecursionError) as exc:
        raise ProtocolError("bad_json", f"not JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise ProtocolError("bad_request", f"a request is a JSON object, got {type(obj).__name__}")
    req_id = obj.pop("id", None)
    if isinstance(req_id, dict | list):
        raise ProtocolError("bad_request", "id must be a string or a number")
    if "cmd" not in obj:
        raise ProtocolError("bad_request", 'missing "cmd"')
    cmd = obj.pop("cmd")
    if not isinstance(cmd, str):
        raise ProtocolError("bad_type", f"cmd must be a string, got {json.dumps(cmd)}")
    if cmd not in COMMANDS:
        raise ProtocolError(
            "unknown_command", f"unknown command {cmd!r}; known: {', '.join(COMMANDS)}"
        )
    fields = COMMANDS[cmd]
    for name in obj:
        if name not in fields:
            known = ", ".join(fields) or "none"
            raise ProtocolError("unknown_field", f"{cmd}: unknown field {name!r} (fields: {known})")
    args: dict[str, float | int] = {}
    for name, (kind, required) in fields.items():
        if name not in obj:
            if required:
                raise ProtocolError("missing_field", f"{cmd}: missing field {name!r}")
            continue
        args[name] = _number(cmd, name, obj[name], kind)
    _check_ranges(cmd, args, cfg)
    return Request(cmd, args, req_id)


def _check_ranges(cmd: str, args: dict[str, float | int], cfg: Config) -> None:
    lim = cfg.limits
    if cmd == "gait":
        speed = args["speed_kph"]
        top = cfg.trajectory.gait.max_speed_kph
        if not 0.0 < speed <= top:
            raise ProtocolError(
                "out_of_range", f"gait: speed_kph must be in (0, {top:g}] km/h, got {speed:g}"
            )
        cycles = args["cycles"]
        most = cfg.daemon.max_gait_cycles
        if not 1 <= cycles <= most:
            raise ProtocolError("out_of_range", f"gait: cycles must be 1 to {most}, got {cycles}")
    elif cmd == "jog":
        target = args["target_deg"]
        if not lim.soft_angle_min_deg <= target <= lim.soft_angle_max_deg:
            raise ProtocolError(
                "out_of_range",
                f"jog: target_deg {target:g} is outside the soft limits "
                f"[{lim.soft_angle_min_deg:g}, {lim.soft_angle_max_deg:g}]°",
            )
        speed = args.get("speed_dps", cfg.trajectory.jog.default_speed_dps)
        top = cfg.trajectory.jog.max_speed_dps
        if not 0.0 < speed <= top:
            raise ProtocolError(
                "out_of_range", f"jog: speed_dps must be in (0, {top:g}] °/s, got {speed:g}"
            )
        args["speed_dps"] = speed


def reply_error(
    kind: str, message: str, req_id: Any = None, details: dict[str, Any] | None = None
) -> bytes:
    """An error reply; ``details`` are extra fields a client may act on (e.g. the highest
    admissible speed of a refused gait)."""
    body: dict[str, Any] = {"ok": False, "error": kind, "message": message, **(details or {})}
    if req_id is not None:
        body["id"] = req_id
    return (json.dumps(body) + "\n").encode()


def reply_ok(fields: dict[str, Any], req_id: Any = None) -> bytes:
    body: dict[str, Any] = {"ok": True, **fields}
    if req_id is not None:
        body["id"] = req_id
    return (json.dumps(body) + "\n").encode()
