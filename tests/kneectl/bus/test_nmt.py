"""kneectl.bus.nmt.wait_for_bootups: the boot-up of each node, and nothing that only looks
like one."""

from __future__ import annotations

import can

from kneectl.bus.nmt import wait_for_bootups


class ScriptedBus:
    """recv() hands out these frames, then None (as a quiet bus after its timeout)."""

    def __init__(self, frames: list[tuple[int, bytes]]) -> None:
        self.frames = [
            can.Message(arbitration_id=cob, data=data, is_extended_id=False)
            for cob, data in frames
        ]
        self.reads = 0

    def recv(self, timeout: float | None = None) -> can.Message | None:
        self.reads += 1
        return self.frames.pop(0) if self.frames else None


def test_each_node_boot_up_is_heard() -> None:
    bus = ScriptedBus([(0x701, b"\0"), (0x080, b""), (0x702, b"\0")])
    assert wait_for_bootups(bus, (1, 2), 5.0) == set()  # type: ignore[arg-type]
    assert bus.reads == 3  # it stops listening once both are in


def test_a_heartbeat_is_not_a_boot_up_and_the_wait_ends() -> None:
    bus = ScriptedBus([(0x701, b"\x7f"), (0x702, b"\0"), (0x701, b"\0\0")])
    assert wait_for_bootups(bus, (1, 2), 0.3) == {1}  # type: ignore[arg-type]


def test_it_ends_when_the_process_that_should_boot_has_ended() -> None:
    bus = ScriptedBus([])
    assert wait_for_bootups(bus, (1, 2), 60.0, alive=lambda: False) == {1, 2}  # type: ignore[arg-type]
    assert bus.reads == 0
