"""Property-based: the EMCY error-code meaning and the CiA 402 statusword decoder take any
16-bit value (a fuzzed bus sends anything) and answer with something well-formed."""

from __future__ import annotations

import re

from hypothesis import given, settings
from hypothesis import strategies as st

from kneectl.bus import cia402
from kneectl.bus.emcy import KNOWN_CODES, describe_error_code

STATES = {
    cia402.NOT_READY,
    cia402.SWITCH_ON_DISABLED,
    cia402.READY_TO_SWITCH_ON,
    cia402.SWITCHED_ON,
    cia402.OPERATION_ENABLED,
    cia402.QUICK_STOP_ACTIVE,
    cia402.FAULT_REACTION_ACTIVE,
    cia402.FAULT,
    cia402.UNKNOWN,
}


@settings(max_examples=500, deadline=None)
@given(code=st.integers(0, 0xFFFFFFFF))
def test_any_error_code_has_a_one_line_meaning_that_starts_with_it(code: int) -> None:
    text = describe_error_code(code)
    assert re.fullmatch(r"0x[0-9A-F]{4} \S.*", text), text
    assert "\n" not in text
    assert text.startswith(f"0x{code & 0xFFFF:04X} ")
    if code & 0xFFFF not in KNOWN_CODES:
        assert "unknown code" in text


@settings(max_examples=500, deadline=None)
@given(statusword=st.integers(0, 0xFFFF))
def test_any_statusword_decodes_to_one_state_and_only_its_state_bits_matter(
    statusword: int,
) -> None:
    state = cia402.decode_state(statusword)
    assert state in STATES
    assert cia402.decode_state(statusword & 0x6F) == state  # bits 0-3, 5, 6 only
    if state == cia402.OPERATION_ENABLED:
        assert statusword & 0x6F == 0x27
