"""PDOs of one node: the CiA 301 rules on their communication and mapping parameters, and
the compiled form the SYNC path uses.

Parameters are objects of the node's EDS (0x1400/0x1600 receive, 0x1800/0x1A00 transmit);
writes go through :class:`ObjectStore` hooks that refuse what CiA 301 refuses:

* COB-ID (sub 1): 11-bit only; bits 0-10 change only while the PDO is invalid (bit 31 set);
  no restricted CAN-ID (CiA 301 7.3.5);
* transmission type (sub 2): 0-240 synchronous, 254/255 event-driven; RTR-only types
  (252, 253) are not supported;
* inhibit time (sub 3) changes only while the PDO is invalid;
* mapping entries change only while the PDO is invalid and sub-index 0 is 0; each must name
  a mappable object of that direction with its exact length; enabling (sub 0 = n) checks
  that the n entries fit in 64 bits.

After any accepted write the PDOs are compiled again, into the tables the compiled cycle
packs and unpacks them by (``layout.PDO_DT``/``ENTRY_DT``: per PDO its COB-ID, transmission
type, timers and per entry the object's slot, size and signedness): the TPDOs carry what the
master mapped, and RPDO data goes where it mapped it. The cycle's side is below: TPDOs at
SYNC and on events, RPDOs received and applied at SYNC (synchronous) or at once.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from firmware_sim.device import SOURCE_PDO, write_object
from firmware_sim.emcy import ERROR_REGISTER_COMMUNICATION, ERROR_REGISTER_GENERIC, emcy
from firmware_sim.frames import (
    COB_FRAME_29BIT,
    COB_INVALID,
    COB_NO_RTR,
    STATE_OPERATIONAL,
    cob_is_restricted,
    decode_mapping,
)
from firmware_sim.layout import (
    KIND_PDO,
    MAX_ENTRIES,
    MAX_PDOS,
    NEVER_NS,
    O_DROP_EVERY_SYNCS,
    O_DROP_TPDO_SYNCS,
    O_ERROR_REGISTER,
    O_MALFORMED_TPDO_SYNCS,
    O_SILENT,
    O_TPDO_DELAY_US,
    SLOT_OF,
    SimArrays,
    cyclic,
)
from firmware_sim.objects import (
    ABORT_INCOMPATIBLE,
    ABORT_NOT_MAPPABLE,
    ABORT_PDO_LENGTH,
    ABORT_UNSUPPORTED_ACCESS,
    ABORT_VALUE_RANGE,
    Key,
    ObjectStore,
    SdoAbort,
    Value,
    bit_length,
    struct_format,
)
from firmware_sim.wire import drop_pdos, enqueue

__all__ = ["EMCY_PDO_LENGTH_ERROR", "EMCY_PDO_LENGTH_EXCEEDED", "PdoSet", "Rpdo", "Tpdo"]

RPDO_COMM = 0x1400
RPDO_MAP = 0x1600
TPDO_COMM = 0x1800
TPDO_MAP = 0x1A00
PDO_NUMBERS = 512  # CiA 301: 0x1400-0x15FF, 0x1800-0x19FF
MAX_PDO_BITS = 64

EMCY_PDO_LENGTH_ERROR = 0x8210  # PDO not processed due to length error
EMCY_PDO_LENGTH_EXCEEDED = 0x8220  # PDO length exceeded

SYNC_TYPES_MAX = 240
EVENT_TYPES = (254, 255)


@dataclass(frozen=True, slots=True)
class Tpdo:
    """A valid TPDO as compiled: what the cycle's table row says, for Python to read."""

    number: int
    cob_id: int
    trans_type: int
    inhibit_s: float
    event_timer_s: float
    keys: tuple[Key, ...]
    fmt: str  # the struct format of the mapped objects, little-endian


@dataclass(frozen=True, slots=True)
class Rpdo:
    number: int
    cob_id: int
    trans_type: int
    keys: tuple[Key, ...]
    fmt: str

    @property
    def synchronous(self) -> bool:
        return self.trans_type <= SYNC_TYPES_MAX


@dataclass(slots=True)
class _Numbers:
    rpdos: list[int] = field(default_factory=list)
    tpdos: list[int] = field(default_factory=list)


class PdoSet:
    """All PDOs of one node: the rules on their parameters and their compiled form."""

    def __init__(self, store: ObjectStore, on_change: Callable[[], None]) -> None:
        self.store = store
        self._on_change = on_change
        self.numbers = _Numbers(
            rpdos=[n for n in range(PDO_NUMBERS) if (RPDO_COMM + n, 1) in store.variables],
            tpdos=[n for n in range(PDO_NUMBERS) if (TPDO_COMM + n, 1) in store.variables],
        )
        if len(self.numbers.rpdos) > MAX_PDOS or len(self.numbers.tpdos) > MAX_PDOS:
            raise ValueError(f"the cycle's tables hold {MAX_PDOS} PDOs per direction")
        self.tpdos: list[Tpdo] = []
        self.rpdos: dict[int, Rpdo] = {}
        for n in self.numbers.rpdos:
            store.on_write(RPDO_COMM + n, self._check_rpdo_comm)
            store.on_write(RPDO_MAP + n, self._check_rpdo_map)
            store.after_write(RPDO_COMM + n, self._changed)
            store.after_write(RPDO_MAP + n, self._changed)
        for n in self.numbers.tpdos:
            store.on_write(TPDO_COMM + n, self._check_tpdo_comm)
            store.on_write(TPDO_MAP + n, self._check_tpdo_map)
            store.after_write(TPDO_COMM + n, self._changed)
            store.after_write(TPDO_MAP + n, self._changed)
        self.compile()

    # --- routing ---------------------------------------------------------------------------

    def rx_cob_ids(self) -> set[int]:
        return set(self.rpdos)

    def tx_cob_ids(self) -> set[int]:
        return {t.cob_id for t in self.tpdos}

    # --- compile ---------------------------------------------------------------------------

    def compile(self) -> None:
        store = self.store
        tpdos: list[Tpdo] = []
        for n in self.numbers.tpdos:
            cob = store.get_int((TPDO_COMM + n, 1))
            if cob & COB_INVALID:
                continue
            keys, fmt = self._mapped(TPDO_MAP + n)
            tpdos.append(
                Tpdo(
                    number=n + 1,
                    cob_id=cob & 0x7FF,
                    trans_type=store.get_int((TPDO_COMM + n, 2)),
                    inhibit_s=_opt_int(store, (TPDO_COMM + n, 3)) * 100e-6,
                    event_timer_s=_opt_int(store, (TPDO_COMM + n, 5)) * 1e-3,
                    keys=tuple(keys),
                    fmt=fmt,
                )
            )
        rpdos: dict[int, Rpdo] = {}
        for n in self.numbers.rpdos:
            cob = store.get_int((RPDO_COMM + n, 1))
            if cob & COB_INVALID:
                continue
            keys, fmt = self._mapped(RPDO_MAP + n)
            rpdos[cob & 0x7FF] = Rpdo(
                number=n + 1,
                cob_id=cob & 0x7FF,
                trans_type=store.get_int((RPDO_COMM + n, 2)),
                keys=tuple(keys),
                fmt=fmt,
            )
        self.tpdos = tpdos
        self.rpdos = rpdos

    def _mapped(self, map_index: int) -> tuple[list[Key], str]:
        count = self.store.get_int((map_index, 0))
        keys: list[Key] = []
        fmt = "<"
        for sub in range(1, count + 1):
            entry = decode_mapping(self.store.get_int((map_index, sub)))
            key = (entry.index, entry.subindex)
            keys.append(key)
            fmt += struct_format(self.store.variables[key]) or ""
        return keys, fmt

    def stage(self, arrays: SimArrays, node: int) -> None:
        """Write the compiled PDOs into the staged tables of ``node`` (the cycle takes them
        when asked: runtime.py's COMMAND_TABLES)."""
        tpdo, tmap = arrays.tpdo_staged[node], arrays.tpdo_map_staged[node]
        rpdo, rmap = arrays.rpdo_staged[node], arrays.rpdo_map_staged[node]
        tpdo[:] = 0
        rpdo[:] = 0
        for t in self.tpdos:
            k = t.number - 1
            _stage_row(tpdo[k], tmap[k], t.cob_id, t.trans_type, t.keys, t.fmt)
            tpdo[k]["inhibit_ns"] = round(t.inhibit_s * 1e9)
            tpdo[k]["event_timer_ns"] = round(t.event_timer_s * 1e9)
        for r in self.rpdos.values():
            k = r.number - 1
            _stage_row(rpdo[k], rmap[k], r.cob_id, r.trans_type, r.keys, r.fmt)

    def _changed(self, key: Key, value: Value) -> None:
        self.compile()
        self._on_change()

    # --- the CiA 301 rules -----------------------------------------------------------------

    def _valid(self, comm_index: int) -> bool:
        return not (self.store.get_int((comm_index, 1)) & COB_INVALID)

    def _check_comm(self, key: Key, value: Value) -> None:
        assert isinstance(value, int)
        index, sub = key
        valid = self._valid(index)
        if sub == 1:
            if value & COB_FRAME_29BIT or value & ~(COB_INVALID | COB_NO_RTR | 0x7FF):
                raise SdoAbort(ABORT_VALUE_RANGE, "only 11-bit CAN-IDs are supported")
            old = self.store.get_int(key)
            if not value & COB_INVALID:
                if valid and (value & 0x7FF) != (old & 0x7FF):
                    raise SdoAbort(
                        ABORT_VALUE_RANGE, "set bit 31 (invalid) before changing the CAN-ID"
                    )
                if cob_is_restricted(value & 0x7FF):
                    raise SdoAbort(ABORT_VALUE_RANGE, f"CAN-ID 0x{value & 0x7FF:03X} is restricted")
        elif sub == 2:
            if not (value <= SYNC_TYPES_MAX or value in EVENT_TYPES):
                raise SdoAbort(ABORT_VALUE_RANGE, f"transmission type {value} not supported")
        elif sub == 3 and valid and value != self.store.get_int(key):
            raise SdoAbort(ABORT_VALUE_RANGE, "inhibit time changes only while the PDO is invalid")

    def _check_map(self, key: Key, value: Value, comm_index: int, transmit: bool) -> None:
        assert isinstance(value, int)
        index, sub = key
        if self._valid(comm_index):
            raise SdoAbort(
                ABORT_UNSUPPORTED_ACCESS, "mapping changes only while the PDO is invalid"
            )
        if sub == 0:
            bits = 0
            for i in range(1, value + 1):
                entry = self.store.get_int((index, i))
                if entry == 0:
                    raise SdoAbort(ABORT_INCOMPATIBLE, f"mapping entry {i} is empty")
                bits += decode_mapping(entry).bits
            if bits > MAX_PDO_BITS:
                raise SdoAbort(ABORT_PDO_LENGTH, f"{bits} bits mapped, a PDO holds 64")
            return
        if self.store.get_int((index, 0)) != 0:
            raise SdoAbort(ABORT_UNSUPPORTED_ACCESS, "set sub-index 0 to 0 before remapping")
        if value == 0:
            return
        mapped = decode_mapping(value)
        var = self.store.variables.get((mapped.index, mapped.subindex))
        direction_ok = var is not None and (var.readable if transmit else var.writable)
        if var is None or not var.pdo_mappable or not direction_ok:
            raise SdoAbort(
                ABORT_NOT_MAPPABLE, f"0x{mapped.index:04X}:{mapped.subindex:02X} is not mappable"
            )
        if bit_length(var) != mapped.bits:
            raise SdoAbort(
                ABORT_NOT_MAPPABLE, f"length {mapped.bits} bits, the object has {bit_length(var)}"
            )

    def _check_rpdo_comm(self, key: Key, value: Value) -> None:
        self._check_comm(key, value)

    def _check_tpdo_comm(self, key: Key, value: Value) -> None:
        self._check_comm(key, value)

    def _check_rpdo_map(self, key: Key, value: Value) -> None:
        self._check_map(key, value, RPDO_COMM + key[0] - RPDO_MAP, transmit=False)

    def _check_tpdo_map(self, key: Key, value: Value) -> None:
        self._check_map(key, value, TPDO_COMM + key[0] - TPDO_MAP, transmit=True)


def _opt_int(store: ObjectStore, key: Key) -> int:
    return store.get_int(key) if key in store.variables else 0


def _stage_row(
    row: np.void, entries: np.ndarray, cob: int, trans_type: int, keys: tuple[Key, ...], fmt: str
) -> None:
    if len(keys) > MAX_ENTRIES:
        raise ValueError(f"the cycle's tables hold {MAX_ENTRIES} mapping entries")
    row["valid"] = 1
    row["cob"] = cob
    row["trans_type"] = trans_type
    row["entries"] = len(keys)
    row["length"] = struct.calcsize(fmt)
    for j, (key, letter) in enumerate(zip(keys, fmt[1:], strict=True)):
        entries[j]["slot"] = SLOT_OF[key]  # every PDO-mappable object has a slot
        entries[j]["size"] = struct.calcsize("<" + letter)
        entries[j]["signed"] = 1 if letter.islower() else 0


# --- the compiled side ---------------------------------------------------------------------


@cyclic
def pack(a: SimArrays, node: int, k: int) -> int:  # pragma: no cover - jitted
    """TPDO ``k``'s data from the mapped objects: 8 bytes as one little-endian word."""
    word = 0
    shift = 0
    entries = a.tpdo_map[node, k]
    for j in range(a.tpdo[node, k].entries):
        e = entries[j]
        mask = (1 << (8 * e.size)) - 1 if e.size < 8 else -1
        word |= (int(a.obj[node, e.slot]) & mask) << shift
        shift += 8 * e.size
    return word


@cyclic
def _send(
    a: SimArrays, node: int, cob: int, dlc: int, word: int, ready_ns: int
) -> None:  # pragma: no cover - jitted
    if a.obj[node, O_SILENT]:
        return
    enqueue(a.cycle, a.queue, node, KIND_PDO, cob, dlc, word, ready_ns)


@cyclic
def sync_tpdos(a: SimArrays, node: int, now_ns: int) -> None:  # pragma: no cover - jitted
    """The synchronous TPDOs of this SYNC (types 0-240), through the fault injection; the
    live objects must be refreshed first."""
    if a.nodes[node].nmt != STATE_OPERATIONAL:
        return
    due = 0
    for k in range(MAX_PDOS):
        p = a.tpdo[node, k]
        if not p.valid or p.trans_type > SYNC_TYPES_MAX:
            continue
        run = a.tpdo_run[node, k]
        if p.trans_type == 0:  # synchronous, acyclic: at SYNC when the data changed
            word = pack(a, node, k)
            if word != run.last_data or run.last_len != p.length:
                run.last_data = word
                run.last_len = p.length
                due |= 1 << k
            continue
        run.sync_count += 1
        if run.sync_count >= p.trans_type:
            run.sync_count = 0
            due |= 1 << k
    if due == 0:
        return
    obj = a.obj
    if obj[node, O_DROP_TPDO_SYNCS]:
        obj[node, O_DROP_TPDO_SYNCS] -= 1
        return
    every = int(obj[node, O_DROP_EVERY_SYNCS])
    if every > 0 and a.cycle[0].syncs % every == 0:
        return
    short = False
    if obj[node, O_MALFORMED_TPDO_SYNCS]:
        obj[node, O_MALFORMED_TPDO_SYNCS] -= 1
        short = True  # the first TPDO of this SYNC one byte short
    ready_ns = now_ns + int(obj[node, O_TPDO_DELAY_US]) * 1000
    for k in range(MAX_PDOS):
        if due & (1 << k):
            p = a.tpdo[node, k]
            _send(a, node, p.cob, p.length - 1 if short else p.length, pack(a, node, k), ready_ns)
            short = False


@cyclic
def event_tpdos(a: SimArrays, node: int, now_ns: int) -> None:  # pragma: no cover - jitted
    """Event-driven TPDOs (254/255): on change of the mapped data (not sooner than the
    inhibit time) and when the event timer expires."""
    if a.nodes[node].nmt != STATE_OPERATIONAL:
        return
    for k in range(MAX_PDOS):
        p = a.tpdo[node, k]
        if not p.valid or not (p.trans_type == 254 or p.trans_type == 255):
            continue
        run = a.tpdo_run[node, k]
        if now_ns - run.last_sent_ns < p.inhibit_ns:
            continue
        word = pack(a, node, k)
        timer_due = p.event_timer_ns > 0 and now_ns - run.last_sent_ns >= p.event_timer_ns
        if word != run.last_data or run.last_len != p.length or timer_due:
            run.last_data = word
            run.last_len = p.length
            run.last_sent_ns = now_ns
            _send(a, node, p.cob, p.length, word, now_ns)


@cyclic
def next_event_ns(a: SimArrays, node: int) -> int:  # pragma: no cover - jitted
    deadline = NEVER_NS
    if a.nodes[node].nmt != STATE_OPERATIONAL:
        return deadline
    for k in range(MAX_PDOS):
        p = a.tpdo[node, k]
        if p.valid and (p.trans_type == 254 or p.trans_type == 255) and p.event_timer_ns > 0:
            deadline = min(deadline, a.tpdo_run[node, k].last_sent_ns + p.event_timer_ns)
    return deadline


@cyclic
def _apply(a: SimArrays, node: int, k: int, word: int, now_ns: int) -> None:  # pragma: no cover
    shift = 0
    entries = a.rpdo_map[node, k]
    for j in range(a.rpdo[node, k].entries):
        e = entries[j]
        bits = 8 * e.size
        value = (word >> shift) & ((1 << bits) - 1)
        if e.signed and value >= 1 << (bits - 1):
            value -= 1 << bits
        write_object(a, node, e.slot, float(value), SOURCE_PDO, now_ns)
        shift += bits


@cyclic
def _length_error(a: SimArrays, node: int, code: int, now_ns: int) -> None:  # pragma: no cover
    register = int(a.obj[node, O_ERROR_REGISTER])
    emcy(a, node, code, register | ERROR_REGISTER_GENERIC | ERROR_REGISTER_COMMUNICATION, now_ns)


@cyclic
def find_rpdo(a: SimArrays, node: int, cob: int) -> int:  # pragma: no cover - jitted
    for k in range(MAX_PDOS):
        if a.rpdo[node, k].valid and a.rpdo[node, k].cob == cob:
            return k
    return -1


@cyclic
def receive_rpdo(
    a: SimArrays, node: int, k: int, dlc: int, word: int, now_ns: int
) -> None:  # pragma: no cover - jitted
    """An RPDO frame: synchronous ones wait for the next SYNC, others apply now."""
    if a.nodes[node].nmt != STATE_OPERATIONAL:
        return
    p = a.rpdo[node, k]
    run = a.rpdo_run[node, k]
    if dlc < p.length:
        if not run.length_error:
            run.length_error = 1
            _length_error(a, node, EMCY_PDO_LENGTH_ERROR, now_ns)
        return
    if dlc > p.length:  # used (its first bytes) with an EMCY once
        if not run.length_error:
            run.length_error = 1
            _length_error(a, node, EMCY_PDO_LENGTH_EXCEEDED, now_ns)
    else:
        run.length_error = 0
    if p.trans_type <= SYNC_TYPES_MAX:
        run.pending = 1
        run.pending_data = word
    else:
        _apply(a, node, k, word, now_ns)


@cyclic
def apply_pending(a: SimArrays, node: int, now_ns: int) -> None:  # pragma: no cover - jitted
    """At SYNC: the synchronous RPDOs received since the previous SYNC take effect."""
    for k in range(MAX_PDOS):
        run = a.rpdo_run[node, k]
        if run.pending:
            run.pending = 0
            _apply(a, node, k, run.pending_data, now_ns)


@cyclic
def stop_pdos(a: SimArrays, node: int) -> None:  # pragma: no cover - jitted
    """Leaving OPERATIONAL (or a reset): pending RPDOs and queued TPDOs are forgotten."""
    for k in range(MAX_PDOS):
        a.rpdo_run[node, k].pending = 0
    drop_pdos(a.cycle, a.queue, node, KIND_PDO)


@cyclic
def take_tables(a: SimArrays, node: int) -> None:  # pragma: no cover - jitted
    """The staged PDO tables of ``node`` become the ones in use. A TPDO keeps its SYNC count
    (a remapping does not restart an every-n-th-SYNC schedule), a pending RPDO is kept if its
    COB-ID still belongs to a valid RPDO; the change detection starts anew."""
    for k in range(MAX_PDOS):
        a.tpdo[node, k] = a.tpdo_staged[node, k]
        a.rpdo[node, k] = a.rpdo_staged[node, k]
        for j in range(MAX_ENTRIES):
            a.tpdo_map[node, k, j] = a.tpdo_map_staged[node, k, j]
            a.rpdo_map[node, k, j] = a.rpdo_map_staged[node, k, j]
        t = a.tpdo_run[node, k]
        t.last_len = -1
        t.last_sent_ns = -NEVER_NS
        r = a.rpdo_run[node, k]
        r.length_error = 0
        if not a.rpdo[node, k].valid:
            r.pending = 0


