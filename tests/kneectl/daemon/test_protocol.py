"""The control socket's request validation: every kind of bad input and its message."""

from __future__ import annotations

import json

import pytest

from kneectl.config import Config, load_config
from kneectl.daemon.protocol import MAX_LINE_BYTES, ProtocolError, parse_request


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config()


# kind of bad input -> (request line, error kind, words the message must contain)
BAD_REQUESTS: dict[str, tuple[bytes, str, str]] = {
    "not JSON": (b"enable please", "bad_json", "not JSON"),
    "truncated JSON": (b'{"cmd": "gait", "speed_kph": 1', "bad_json", "not JSON"),
    "not an object": (b'["enable"]', "bad_request", "JSON object, got list"),
    "a bare number": (b"42", "bad_request", "JSON object, got int"),
    "missing cmd": (b'{"speed_kph": 1}', "bad_request", 'missing "cmd"'),
    "cmd not a string": (b'{"cmd": 7}', "bad_type", "cmd must be a string"),
    "unknown command": (b'{"cmd": "fly"}', "unknown_command", "unknown command 'fly'"),
    "unknown field": (
        b'{"cmd": "enable", "force": true}',
        "unknown_field",
        "unknown field 'force'",
    ),
    "missing field": (
        b'{"cmd": "gait", "speed_kph": 1.0}',
        "missing_field",
        "missing field 'cycles'",
    ),
    "string for a number": (
        b'{"cmd": "gait", "speed_kph": "fast", "cycles": 3}',
        "bad_type",
        "speed_kph must be a number",
    ),
    "bool for a number": (
        b'{"cmd": "jog", "target_deg": true}',
        "bad_type",
        "target_deg must be a number",
    ),
    "fraction for a count": (
        b'{"cmd": "gait", "speed_kph": 1.0, "cycles": 2.5}',
        "bad_type",
        "cycles must be a whole number",
    ),
    "detach not a bool": (
        b'{"cmd": "gait", "speed_kph": 1.0, "cycles": 2, "detach": 1}',
        "bad_type",
        "detach must be true or false",
    ),
    "keepalive with a field": (
        b'{"cmd": "keepalive", "for_s": 1}',
        "unknown_field",
        "unknown field 'for_s'",
    ),
    "NaN": (b'{"cmd": "jog", "target_deg": NaN}', "bad_json", "NaN is not a number JSON allows"),
    "Infinity": (b'{"cmd": "jog", "target_deg": Infinity}', "bad_json", "Infinity"),
    "target below the soft limits": (
        b'{"cmd": "jog", "target_deg": -3}',
        "out_of_range",
        "outside the soft limits [0, 60]",
    ),
    "target above the soft limits": (
        b'{"cmd": "jog", "target_deg": 61}',
        "out_of_range",
        "outside the soft limits",
    ),
    "jog speed above the limit": (
        b'{"cmd": "jog", "target_deg": 20, "speed_dps": 500}',
        "out_of_range",
        "speed_dps must be in (0, 90]",
    ),
    "jog speed zero": (
        b'{"cmd": "jog", "target_deg": 20, "speed_dps": 0}',
        "out_of_range",
        "speed_dps must be in",
    ),
    "gait speed above the limit": (
        b'{"cmd": "gait", "speed_kph": 5, "cycles": 3}',
        "out_of_range",
        "speed_kph must be in (0, 1.35]",
    ),
    "negative gait speed": (
        b'{"cmd": "gait", "speed_kph": -1, "cycles": 3}',
        "out_of_range",
        "speed_kph must be in",
    ),
    "no gait cycles": (
        b'{"cmd": "gait", "speed_kph": 1, "cycles": 0}',
        "out_of_range",
        "cycles must be 1 to 1000",
    ),
    "too many gait cycles": (
        b'{"cmd": "gait", "speed_kph": 1, "cycles": 100000}',
        "out_of_range",
        "cycles must be 1 to 1000",
    ),
    "not UTF-8": (b'{"cmd": "\xff\xfe"}', "bad_encoding", "not UTF-8"),
    "empty line": (b"   ", "empty", "empty request"),
    "line too long": (
        b'{"cmd": "status", "x": "' + b"a" * MAX_LINE_BYTES + b'"}',
        "too_long",
        f"longer than {MAX_LINE_BYTES} bytes",
    ),
    "id that is an object": (
        b'{"cmd": "status", "id": {}}',
        "bad_request",
        "id must be a string or a number",
    ),
    "deeply nested JSON": (b"[" * 100000 + b"]" * 100000, "too_long", "longer than"),
}


@pytest.mark.parametrize("kind", sorted(BAD_REQUESTS))
def test_bad_request_is_refused_with_a_message_naming_the_problem(cfg: Config, kind: str) -> None:
    line, error, words = BAD_REQUESTS[kind]
    with pytest.raises(ProtocolError) as info:
        parse_request(line, cfg)
    assert info.value.kind == error
    assert words in info.value.message


def test_there_are_at_least_15_kinds_of_bad_input() -> None:
    assert len(BAD_REQUESTS) >= 15


@pytest.mark.parametrize(
    ("line", "cmd", "args"),
    [
        (b'{"cmd": "status"}', "status", {}),
        (b'{"cmd": "enable", "id": 7}', "enable", {}),
        (b'{"cmd": "gait", "speed_kph": 1, "cycles": 3}', "gait", {"speed_kph": 1.0, "cycles": 3}),
        (
            b'{"cmd": "gait", "speed_kph": 1.3, "cycles": 3.0}',
            "gait",
            {"speed_kph": 1.3, "cycles": 3},
        ),
        (b'{"cmd": "jog", "target_deg": 30}', "jog", {"target_deg": 30.0, "speed_dps": 30.0}),
        (b'{"cmd": "keepalive"}', "keepalive", {}),
        (
            b'{"cmd": "gait", "speed_kph": 1, "cycles": 3, "detach": true}',
            "gait",
            {"speed_kph": 1.0, "cycles": 3, "detach": True},
        ),
        (
            b'{"cmd": "jog", "target_deg": 0, "speed_dps": 90}',
            "jog",
            {"target_deg": 0.0, "speed_dps": 90.0},
        ),
    ],
)
def test_good_requests(cfg: Config, line: bytes, cmd: str, args: dict[str, float]) -> None:
    request = parse_request(line, cfg)
    assert request.cmd == cmd
    assert request.args == args
    assert isinstance(request.args.get("cycles", 0), int)


def test_id_is_kept_for_the_reply(cfg: Config) -> None:
    assert parse_request(json.dumps({"cmd": "stop", "id": "abc"}).encode(), cfg).id == "abc"
