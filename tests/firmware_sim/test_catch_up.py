"""A simulator that fell behind the bus answers only the newest SYNC (firmware_sim/cycle.py):
never an old SYNC's TPDOs as this one's, and every other queued frame still handled."""

from __future__ import annotations

from tests.firmware_sim.rig import CFG, SYNC, Rig, tpdos

DRIVE, SENSOR = CFG.bus.drive_node_id, CFG.bus.sensor_node_id
ONE_ANSWER = sorted([0x180 + DRIVE, 0x180 + SENSOR, 0x280 + DRIVE])


def test_one_sync_is_answered_with_every_synchronous_tpdo() -> None:
    with Rig() as rig:
        rig.send(SYNC)
        assert sorted(tpdos(rig.step())) == ONE_ANSWER
        assert rig.sim.stale_syncs == 0


def test_syncs_queued_behind_each_other_get_one_answer() -> None:
    with Rig() as rig:
        for _ in range(3):
            rig.send(SYNC)
        assert sorted(tpdos(rig.step())) == ONE_ANSWER
        assert rig.sim.stale_syncs == 2
        assert rig.sim.sync_count == 1  # the one answered


def test_syncs_read_one_at_a_time_are_all_answered() -> None:
    with Rig() as rig:
        answers = []
        for _ in range(5):
            rig.send(SYNC)
            answers.append(sorted(tpdos(rig.step())))
        assert answers == [ONE_ANSWER] * 5
        assert rig.sim.stale_syncs == 0


def test_other_frames_between_stale_syncs_are_still_handled() -> None:
    """An SDO request queued between two stale SYNCs is answered: only SYNCs are skipped."""
    upload_device_type = bytes([0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0])  # 0x1000:00
    with Rig() as rig:
        for cob, data in ((SYNC, b""), (0x600 + DRIVE, upload_device_type), (SYNC, b""),
                          (SYNC, b"")):
            rig.send(cob, data)
        first = rig.step()
        assert [s.cob_id for s in first].count(0x580 + DRIVE) == 1
        assert sorted(tpdos(first)) == ONE_ANSWER
        assert rig.sim.stale_syncs == 2
        rig.send(SYNC)
        assert sorted(tpdos(rig.step())) == ONE_ANSWER  # caught up: the next one answered
