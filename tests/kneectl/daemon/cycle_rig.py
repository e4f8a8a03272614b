"""The cycle's records, controller and rings as plain arrays, for calling its stages directly
(kneectl/daemon/stages.py, kneectl/daemon/safety.py) without a bus or a process."""

from __future__ import annotations

from typing import Any

import numpy as np

from kneectl.bus.frames import FRAME_SIZE, WIRE_UDP_MULTICAST
from kneectl.config import Config
from kneectl.daemon.engine import controller_arrays, cycle_records, loop_parameters
from kneectl.daemon.layout import (
    MAILBOX,
    STATUS,
    Controller,
    Event,
    Shared,
    events_ring,
    telemetry_ring,
)


def frame(cob: int, data: bytes, flags: int = 0) -> np.ndarray:
    """A decoded frame vector (kneectl/bus/frames.py F_*)."""
    from kneectl.bus import frames

    f = np.zeros(FRAME_SIZE, np.int64)
    f[frames.F_ID] = cob
    f[frames.F_DLC] = len(data)
    f[frames.F_FLAGS] = flags
    f[frames.F_DATA : frames.F_DATA + len(data)] = np.frombuffer(data, np.uint8)
    return f


_BUILT: dict[int, tuple[Config, np.ndarray, Controller]] = {}


def _built(cfg: Config) -> tuple[np.ndarray, Controller]:
    """Params and controller arrays of a config, built once (a gait fit is milliseconds)."""
    if id(cfg) not in _BUILT:
        _BUILT[id(cfg)] = (
            cfg,
            loop_parameters(cfg, WIRE_UDP_MULTICAST, 99, 16),
            controller_arrays(cfg),
        )
    _cfg, params, ctl = _BUILT[id(cfg)]
    return params.copy(), Controller(*(a.copy() for a in ctl))


class Rig:
    """One cycle's worth of state; the properties are records (np.void views: a stage that
    writes a field writes the array)."""

    def __init__(self, cfg: Config, *, events: int = 64, telemetry: int = 8) -> None:
        self.cfg = cfg
        self.params, self.ctl = _built(cfg)
        self.records = cycle_records()
        self.events = events_ring(events)
        self.telemetry = telemetry_ring(telemetry)
        self.mailbox = np.zeros(1, MAILBOX)
        self.status = np.zeros(1, STATUS)
        self.shared = Shared(self.mailbox, self.status, self.telemetry, self.events)

    @property
    def p(self) -> Any:
        return self.params[0]

    @property
    def rx(self) -> Any:
        return self.records.rx[0]

    @property
    def m(self) -> Any:
        return self.records.measurement[0]

    @property
    def c(self) -> Any:
        return self.records.cycle[0]

    @property
    def mo(self) -> Any:
        return self.records.motion[0]

    @property
    def o(self) -> Any:
        return self.records.output[0]

    @property
    def tm(self) -> Any:
        return self.records.timing[0]

    @property
    def mb(self) -> Any:
        return self.mailbox[0]

    def event_rows(self, kind: Event | None = None) -> list[Any]:
        rows = self.events.rows[: int(self.events.head[0]["written"])]
        return [r for r in rows if kind is None or r["kind"] == kind]
