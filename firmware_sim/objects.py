"""The object dictionary of one simulated node: what exists comes from the EDS (read by
``canopen.objectdictionary.import_od``), what it holds lives here.

Four kinds of entries:

* stored values: start at the EDS default (or a boot value the simulator derives from the
  config, as if the device had it in non-volatile memory) and change by SDO;
* shared values: the objects the compiled cycle uses (firmware_sim/layout.py ``SLOT_KEYS``)
  live in its arrays; reads go there, and every write (SDO, NMT reset) is handed on to
  the cycle, which may change them too (an RPDO, a live value such as the statusword);
* live values: read through a getter bound by the application;
* write hooks: run before a value is stored; they refuse what the device refuses by raising
  :class:`SdoAbort` with the CiA 301 abort code.

The SDO server (``sdo_server.py``) and the PDO machinery (``pdo.py``) both go through here, so
the access rules are written once.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterable, Mapping
from typing import Any

from canopen.objectdictionary import ObjectDictionary, ODArray, ODRecord, ODVariable
from canopen.objectdictionary import datatypes as dt

__all__ = [
    "ABORT_COMMAND",
    "ABORT_DEVICE_STATE",
    "ABORT_GENERAL",
    "ABORT_INCOMPATIBLE",
    "ABORT_LENGTH_HIGH",
    "ABORT_LENGTH_LOW",
    "ABORT_NOT_MAPPABLE",
    "ABORT_NO_OBJECT",
    "ABORT_NO_SUBINDEX",
    "ABORT_PDO_LENGTH",
    "ABORT_READ_ONLY",
    "ABORT_TIMEOUT",
    "ABORT_TOGGLE",
    "ABORT_UNSUPPORTED_ACCESS",
    "ABORT_VALUE_HIGH",
    "ABORT_VALUE_LOW",
    "ABORT_VALUE_RANGE",
    "ABORT_WRITE_ONLY",
    "Getter",
    "Hook",
    "Key",
    "ObjectStore",
    "SdoAbort",
    "SharedWriter",
    "Value",
    "bit_length",
    "decode",
    "encode",
    "struct_format",
]

# CiA 301 SDO abort codes (the ones this server gives)
ABORT_TOGGLE = 0x05030000  # toggle bit not alternated
ABORT_TIMEOUT = 0x05040000  # SDO protocol timed out
ABORT_COMMAND = 0x05040001  # client/server command specifier not valid or unknown
ABORT_UNSUPPORTED_ACCESS = 0x06010000  # unsupported access to an object
ABORT_WRITE_ONLY = 0x06010001  # attempt to read a write-only object
ABORT_READ_ONLY = 0x06010002  # attempt to write a read-only object
ABORT_NO_OBJECT = 0x06020000  # object does not exist in the object dictionary
ABORT_NOT_MAPPABLE = 0x06040041  # object cannot be mapped to the PDO
ABORT_PDO_LENGTH = 0x06040042  # number and length of mapped objects exceed PDO length
ABORT_INCOMPATIBLE = 0x06040043  # general parameter incompatibility
ABORT_LENGTH_HIGH = 0x06070012  # data type does not match, length too high
ABORT_LENGTH_LOW = 0x06070013  # data type does not match, length too low
ABORT_NO_SUBINDEX = 0x06090011  # sub-index does not exist
ABORT_VALUE_RANGE = 0x06090030  # invalid value for parameter
ABORT_VALUE_HIGH = 0x06090031  # value of parameter written too high
ABORT_VALUE_LOW = 0x06090032  # value of parameter written too low
ABORT_GENERAL = 0x08000000  # general error
ABORT_DEVICE_STATE = 0x08000022  # data cannot be transferred because of the device state

Key = tuple[int, int]
Value = int | float | str | bytes
Getter = Callable[[], Value]
Hook = Callable[[Key, Value], None]
SharedWriter = Callable[[Value, bool], None]  # (value, from a reset)

# struct formats of the fixed-size CANopen types
_FORMATS: dict[int, str] = {
    dt.BOOLEAN: "?",
    dt.INTEGER8: "b",
    dt.INTEGER16: "h",
    dt.INTEGER32: "i",
    dt.INTEGER64: "q",
    dt.UNSIGNED8: "B",
    dt.UNSIGNED16: "H",
    dt.UNSIGNED32: "I",
    dt.UNSIGNED64: "Q",
    dt.REAL32: "f",
    dt.REAL64: "d",
}


class SdoAbort(Exception):  # noqa: N818 - CiA 301 calls it an abort
    """A refused access, carrying the CiA 301 abort code."""

    def __init__(self, code: int, reason: str = "") -> None:
        self.code = code
        self.reason = reason
        super().__init__(f"SDO abort 0x{code:08X}" + (f": {reason}" if reason else ""))


def struct_format(var: ODVariable) -> str | None:
    """The little-endian struct letter of a fixed-size type (None for strings and domains)."""
    return None if var.data_type is None else _FORMATS.get(var.data_type)


def bit_length(var: ODVariable) -> int:
    """Size of a fixed-size object in bits (as PDO mapping entries give it)."""
    fmt = struct_format(var)
    return 8 * struct.calcsize("<" + fmt) if fmt else 0


def _flatten(od: ObjectDictionary) -> dict[Key, ODVariable]:
    out: dict[Key, ODVariable] = {}
    for obj in od.values():
        if isinstance(obj, ODVariable):
            out[(obj.index, 0)] = obj
        elif isinstance(obj, ODRecord | ODArray):
            for sub in obj.values():
                out[(obj.index, sub.subindex)] = sub
    return out


class ObjectStore:
    """Values, live getters and write hooks over one node's EDS."""

    def __init__(self, od: ObjectDictionary, boot_values: Mapping[Key, Value] | None = None):
        self.od = od
        self.variables = _flatten(od)
        self._indices = {index for index, _ in self.variables}
        self.boot: dict[Key, Value] = {}
        for key, var in self.variables.items():
            default = var.value if var.value is not None else var.default
            self.boot[key] = _zero(var) if default is None else default
        for key, value in (boot_values or {}).items():
            if key not in self.variables:
                raise KeyError(f"boot value for 0x{key[0]:04X}:{key[1]:02X}, not in the EDS")
            self.boot[key] = value
        self.values: dict[Key, Value] = dict(self.boot)
        self._getters: dict[Key, Getter] = {}
        self._shared: dict[Key, SharedWriter] = {}
        self._hooks: dict[int, list[Hook]] = {}
        self._after: dict[int, list[Hook]] = {}

    # --- wiring by the application -----------------------------------------------------------

    def bind_live(self, key: Key, getter: Getter) -> None:
        """Reads of ``key`` (SDO, TPDO) call ``getter`` instead of the stored value."""
        self.variable(*key)
        self._getters[key] = getter

    def bind_shared(self, key: Key, read: Getter, write: SharedWriter) -> None:
        """``key`` lives elsewhere (the cycle's arrays): reads call ``read``, and every value
        stored (a write, or a reset to the boot value) is passed to ``write``, now too."""
        self.bind_live(key, read)
        self._shared[key] = write
        write(self.values[key], True)

    def on_write(self, index: int, hook: Hook) -> None:
        """``hook(key, value)`` runs before a write to any sub-index of ``index`` is stored."""
        self._hooks.setdefault(index, []).append(hook)

    def after_write(self, index: int, hook: Hook) -> None:
        """``hook(key, value)`` runs after a write to ``index`` was stored."""
        self._after.setdefault(index, []).append(hook)

    # --- internal access (no rules) ------------------------------------------------------------

    def variable(self, index: int, subindex: int) -> ODVariable:
        """The EDS entry, or SdoAbort 0x06020000 / 0x06090011."""
        var = self.variables.get((index, subindex))
        if var is None:
            if index not in self._indices:
                raise SdoAbort(ABORT_NO_OBJECT, f"0x{index:04X} does not exist")
            raise SdoAbort(ABORT_NO_SUBINDEX, f"0x{index:04X} has no sub-index {subindex}")
        return var

    def get(self, key: Key) -> Value:
        getter = self._getters.get(key)
        return getter() if getter is not None else self.values[key]

    def get_int(self, key: Key) -> int:
        value = self.get(key)
        assert isinstance(value, int), key
        return value

    def get_float(self, key: Key) -> float:
        value = self.get(key)
        assert isinstance(value, int | float), key
        return float(value)

    def getter(self, key: Key) -> Getter:
        """A zero-argument reader of ``key``, for the compiled TPDOs."""
        live = self._getters.get(key)
        if live is not None:
            return live
        values = self.values
        return lambda: values[key]

    def reset(self, indices: Iterable[int]) -> None:
        """Values of the given indices back to their boot values (NMT resets)."""
        wanted = set(indices)
        for key, value in self.boot.items():
            if key[0] in wanted:
                self.values[key] = value
                shared = self._shared.get(key)
                if shared is not None:
                    shared(value, True)

    # --- access by the bus ---------------------------------------------------------------------

    def sdo_read(self, index: int, subindex: int) -> bytes:
        var = self.variable(index, subindex)
        if not var.readable:
            raise SdoAbort(ABORT_WRITE_ONLY, f"0x{index:04X}:{subindex:02X} is write-only")
        return encode(var, self.get((index, subindex)))

    def check_writable(self, index: int, subindex: int) -> ODVariable:
        var = self.variable(index, subindex)
        if not var.writable:
            raise SdoAbort(ABORT_READ_ONLY, f"0x{index:04X}:{subindex:02X} is read-only")
        return var

    def check_length(self, var: ODVariable, size_bytes: int) -> None:
        fmt = struct_format(var)
        if fmt is None:
            return
        expected = struct.calcsize("<" + fmt)
        if size_bytes > expected:
            raise SdoAbort(ABORT_LENGTH_HIGH, f"{size_bytes} bytes for a {expected}-byte object")
        if size_bytes < expected:
            raise SdoAbort(ABORT_LENGTH_LOW, f"{size_bytes} bytes for a {expected}-byte object")

    def sdo_write(self, index: int, subindex: int, data: bytes) -> None:
        var = self.check_writable(index, subindex)
        self.check_length(var, len(data))
        self.write((index, subindex), decode(var, data))

    def write(self, key: Key, value: Value) -> None:
        """Range check, hooks, store, after-hooks: an SDO or RPDO write of a decoded value."""
        var = self.variables[key]
        if isinstance(value, int | float) and not isinstance(value, bool):
            if var.max is not None and value > var.max:
                raise SdoAbort(ABORT_VALUE_HIGH, f"{value} > {var.max}")
            if var.min is not None and value < var.min:
                raise SdoAbort(ABORT_VALUE_LOW, f"{value} < {var.min}")
        for hook in self._hooks.get(key[0], ()):
            hook(key, value)
        self.values[key] = value
        shared = self._shared.get(key)
        if shared is not None:
            shared(value, False)
        for hook in self._after.get(key[0], ()):
            hook(key, value)


def _zero(var: ODVariable) -> Value:
    if var.data_type in (dt.VISIBLE_STRING, dt.UNICODE_STRING):
        return ""
    if var.data_type in (dt.OCTET_STRING, dt.DOMAIN):
        return b""
    if var.data_type in (dt.REAL32, dt.REAL64):
        return 0.0
    return 0


def encode(var: ODVariable, value: Value) -> bytes:
    """The bytes of ``value`` as the object's type (little-endian, CiA 301)."""
    fmt = struct_format(var)
    if fmt is not None:
        return struct.pack("<" + fmt, value)
    if isinstance(value, str):
        return value.encode("ascii", errors="replace")
    if isinstance(value, bytes):
        return value
    raise TypeError(f"cannot encode {value!r} as 0x{var.data_type:04X}")


def decode(var: ODVariable, data: bytes) -> Value:
    fmt = struct_format(var)
    if fmt is not None:
        value: Any = struct.unpack("<" + fmt, data)[0]
        return int(value) if isinstance(value, bool) else value
    if var.data_type in (dt.VISIBLE_STRING, dt.UNICODE_STRING):
        return data.decode("ascii", errors="replace").rstrip("\x00")
    return bytes(data)
