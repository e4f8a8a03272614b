"""The arrays the compiled cycle (firmware_sim/cycle.py) and the Python side share.

Every field has a name: singletons are one-element numpy record arrays (numba reads and
writes their fields by name, ``a.leg[0].time_ns``), tables are record arrays with a row per
node or PDO, the object values are one float64 row per node indexed by ``O_*`` slots.

Who writes what (the rule that makes the two threads safe without a lock): the cycle writes
every array here, except ``mailbox`` (Python writes the request, the cycle the answer), the
``*_staged`` tables (Python writes them, then asks the cycle by mailbox to take them) and
the rings' producer sides (``tx_ring`` is filled by Python). Python reads anything at any
time; an 8-byte field is never torn on x86-64, and nothing Python reads needs two fields to
agree.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple, TypeVar, cast

import numpy as np
from numba import njit

__all__ = ["SimArrays", "cyclic", "new_arrays"]

# The decorator of every function of the cycle: compiled once into numba's cache, the GIL
# released, and without numba's reference counting (``_nrt=False``). The arrays belong to the
# Simulator for as long as the cycle runs, so counting references to them is work without a
# purpose; without it nothing can allocate (a function that would is refused when it is
# compiled), and passing ``SimArrays`` (40 arrays) to a function that is not inlined costs
# nanoseconds instead of the 0.9 µs that counting its 40 references took (measured on the
# sensor's reading: 938 ns a call with, 7 ns without; docs/firmware_sim.md).
_CYCLIC: Any = njit(cache=True, nogil=True, _nrt=False)  # type: ignore[call-overload]
_F = TypeVar("_F", bound=Callable[..., Any])


def cyclic(fn: _F) -> _F:
    return cast(_F, _CYCLIC(fn))

# --- nodes ----------------------------------------------------------------------------------
DRIVE = 0
SENSOR = 1
NODES = 2

# --- object slots: the objects the cycle reads or writes -------------------------------------
# One list: the slot of an object is its position here; a node uses the slots of the objects
# its EDS has. ``live`` objects are computed by the cycle (statusword, position, ...).
SLOT_KEYS: tuple[tuple[int, int], ...] = (
    (0x1001, 0),  # error register (the cycle sends the EMCYs)
    (0x1006, 0),  # communication cycle period, µs
    (0x1014, 0),  # COB-ID EMCY
    (0x1017, 0),  # producer heartbeat time, ms
    *((0x5F00, sub) for sub in range(1, 16)),  # fault injection (firmware_sim/faults.py)
    (0x6000, 0),  # sensor: operating parameters
    (0x6001, 0),  # sensor: measuring units per revolution
    (0x6002, 0),  # sensor: total measuring range (live)
    (0x6003, 0),  # sensor: preset value
    (0x6004, 0),  # sensor: position value (live)
    (0x6500, 0),  # sensor: operating status (live)
    (0x6007, 0),  # abort connection option code
    (0x603F, 0),  # error code (live)
    (0x6040, 0),  # controlword
    (0x6041, 0),  # statusword (live)
    (0x605A, 0),  # quick stop option code
    (0x605E, 0),  # fault reaction option code
    (0x6060, 0),  # modes of operation
    (0x6061, 0),  # modes of operation display (live)
    (0x6064, 0),  # position actual value (live)
    (0x606C, 0),  # velocity actual value (live)
    (0x6071, 0),  # target torque
    (0x6072, 0),  # max torque
    (0x6076, 0),  # motor rated torque, µN·m
    (0x6077, 0),  # torque actual value (live)
    (0x6084, 0),  # profile deceleration
    (0x6085, 0),  # quick stop deceleration
)
SLOTS = len(SLOT_KEYS)
SLOT_OF: dict[tuple[int, int], int] = {key: i for i, key in enumerate(SLOT_KEYS)}


def _slot(index: int, sub: int = 0) -> int:
    return SLOT_OF[(index, sub)]


O_ERROR_REGISTER = _slot(0x1001)
O_CYCLE_PERIOD_US = _slot(0x1006)
O_EMCY_COB = _slot(0x1014)
O_HEARTBEAT_MS = _slot(0x1017)
O_SILENT = _slot(0x5F00, 1)
O_HEARTBEAT_SILENT = _slot(0x5F00, 2)
O_DROP_TPDO_SYNCS = _slot(0x5F00, 3)
O_TPDO_DELAY_US = _slot(0x5F00, 4)
O_MALFORMED_TPDO_SYNCS = _slot(0x5F00, 5)
O_OVER_CURRENT = _slot(0x5F00, 6)
O_UNDER_VOLTAGE = _slot(0x5F00, 7)
O_DISTURBANCE_NM = _slot(0x5F00, 8)
O_SENSOR_STUCK = _slot(0x5F00, 9)
O_SENSOR_JUMP_DEG = _slot(0x5F00, 10)
O_DROP_EVERY_SYNCS = _slot(0x5F00, 11)
O_SENSOR_JUMP_EVERY_SYNCS = _slot(0x5F00, 12)
O_TORQUE_LAG_SYNCS = _slot(0x5F00, 13)
O_TORQUE_IGNORED = _slot(0x5F00, 14)
O_CONTROLWORD_IGNORED = _slot(0x5F00, 15)
O_OPERATING_PARAMETERS = _slot(0x6000)
O_RESOLUTION = _slot(0x6001)
O_MEASURING_RANGE = _slot(0x6002)
O_PRESET = _slot(0x6003)
O_POSITION_VALUE = _slot(0x6004)
O_OPERATING_STATUS = _slot(0x6500)
O_ABORT_CONNECTION = _slot(0x6007)
O_ERROR_CODE = _slot(0x603F)
O_CONTROLWORD = _slot(0x6040)
O_STATUSWORD = _slot(0x6041)
O_QUICK_STOP_OPTION = _slot(0x605A)
O_FAULT_REACTION_OPTION = _slot(0x605E)
O_MODE = _slot(0x6060)
O_MODE_DISPLAY = _slot(0x6061)
O_POSITION = _slot(0x6064)
O_VELOCITY = _slot(0x606C)
O_TARGET_TORQUE = _slot(0x6071)
O_MAX_TORQUE = _slot(0x6072)
O_RATED_TORQUE = _slot(0x6076)
O_TORQUE = _slot(0x6077)
O_PROFILE_DECELERATION = _slot(0x6084)
O_QUICK_STOP_DECELERATION = _slot(0x6085)

LIVE_SLOTS = frozenset(
    {
        O_MEASURING_RANGE,
        O_POSITION_VALUE,
        O_OPERATING_STATUS,
        O_ERROR_CODE,
        O_STATUSWORD,
        O_MODE_DISPLAY,
        O_POSITION,
        O_VELOCITY,
        O_TORQUE,
    }
)

# --- time -----------------------------------------------------------------------------------
NEVER_NS = np.iinfo(np.int64).max // 2  # a deadline that does not come (still addable)

# --- PDOs -----------------------------------------------------------------------------------
MAX_PDOS = 4  # per direction and node (the drive's EDS has 4, the sensor's 2)
MAX_ENTRIES = 8  # mapping entries per PDO

PDO_DT = np.dtype(
    [
        ("valid", np.int64),
        ("cob", np.int64),
        ("trans_type", np.int64),
        ("inhibit_ns", np.int64),  # TPDO
        ("event_timer_ns", np.int64),  # TPDO
        ("entries", np.int64),
        ("length", np.int64),  # bytes
    ]
)
# a mapping entry: the slot, its size in bytes, 1 if signed (RPDO decoding)
ENTRY_DT = np.dtype([("slot", np.int64), ("size", np.int64), ("signed", np.int64)])
TPDO_RUN_DT = np.dtype(
    [
        ("sync_count", np.int64),
        ("last_len", np.int64),  # -1: never sent (type 0 and event types compare with it)
        ("last_data", np.int64),  # the 8 bytes as one little-endian word
        ("last_sent_ns", np.int64),
    ]
)
RPDO_RUN_DT = np.dtype(
    [
        ("pending", np.int64),  # a synchronous RPDO waiting for the next SYNC
        ("pending_data", np.int64),
        ("length_error", np.int64),  # an EMCY was sent for this episode
    ]
)

# --- receive routing: what the cycle does with a frame, by COB-ID (bits) ----------------------
ROUTE_SYNC = 1  # << node: the node consumes this SYNC
ROUTE_RPDO = 4  # << node: an RPDO of the node
ROUTE_HEARTBEAT = 16  # << node: a heartbeat the node's 0x1016 monitors
ROUTE_PYTHON = 64  # NMT and SDO requests: handed to the Python side
ROUTE_OWN = 128  # transmitted by one of our nodes: our own frame back (udp_multicast)
COB_IDS = 2048

# --- heartbeat consumer (0x1016) ------------------------------------------------------------
MAX_CONSUMERS = 4
CONSUMER_DT = np.dtype(
    [("node_id", np.int64), ("timeout_ns", np.int64), ("seen_ns", np.int64)]  # seen -1: unarmed
)

# --- the records -----------------------------------------------------------------------------
NODE_DT = np.dtype(
    [
        ("node_id", np.int64),
        ("nmt", np.int64),  # NMT state as the heartbeat carries it
        ("heartbeat_next_ns", np.int64),
    ]
)
MACHINE_DT = np.dtype(
    [("state", np.int64), ("error_code", np.int64), ("previous_controlword", np.int64)]
)
DRIVE_DT = np.dtype(
    [
        ("gear_ratio", np.float64),
        ("gear_efficiency", np.float64),
        ("counts_per_turn", np.int64),
        ("master_node_id", np.int64),
        ("encoder_zero_rad", np.float64),
        ("torque_permille", np.int64),
        ("internal_limit", np.int64),
        ("sync_lost", np.int64),
        ("under_voltage", np.int64),  # the injected supply fault persists
    ]
)
SENSOR_DT = np.dtype(
    [
        ("offset_rad", np.float64),
        ("noise_rad", np.float64),
        ("preset_counts", np.int64),
        ("frozen", np.int64),
        ("frozen_counts", np.int64),
        ("rng", np.uint64),  # the noise generator's state (sensor.py)
    ]
)
LEG_DT = np.dtype(
    [
        ("time_ns", np.int64),  # the clock time the state belongs to
        ("step_ns", np.int64),
        ("steps", np.int64),
        ("motor_torque_nm", np.float64),  # at the joint, from the drive
        ("disturbance_nm", np.float64),  # injected push
    ]
)
CYCLE_DT = np.dtype(
    [
        # the socket and the two event fds
        ("fd", np.int64),
        ("wire", np.int64),
        ("addr_len", np.int64),
        ("wake_fd", np.int64),  # Python -> cycle: mailbox or tx ring
        ("notify_fd", np.int64),  # cycle -> Python: rx ring, mailbox answered
        ("stop", np.int64),
        ("until_idle", np.int64),  # return once nothing is waiting (in-process tests)
        # timing
        ("started_ns", np.int64),
        ("idle_tick_ns", np.int64),
        ("last_tick_ns", np.int64),
        ("sync_lost_periods", np.int64),
        ("last_sync_ns", np.int64),  # -1: none yet
        ("sync_period_ns", np.float64),  # measured (0: not yet)
        # the stall watch (firmware_sim/stalls.py): the worst of each, and how many stalls
        ("stall_report_ns", np.int64),  # a stall this long or longer is reported
        ("stalls", np.int64),
        ("wake_late_max_ns", np.int64),
        ("pass_max_ns", np.int64),
        ("sync_gap_max_ns", np.int64),
        ("answer_late_ns", np.int64),  # a SYNC's TPDOs all out later than this: a late answer
        ("answer_sync_ns", np.int64),  # the SYNC whose answer is on its way
        ("answer_first", np.int64),  # queue orders of its TPDOs: first..last
        ("answer_last", np.int64),
        ("answer_open", np.int64),  # of them, not yet out
        ("answer_max_ns", np.int64),
        ("late_answers", np.int64),
        ("late_run", np.int64),  # late answers in a row, now
        ("late_run_max", np.int64),
        # counters
        ("syncs", np.int64),
        ("stale_syncs", np.int64),
        ("frames_in", np.int64),
        ("frames_out", np.int64),
        ("send_errors", np.int64),
        ("receive_errors", np.int64),
        ("python_drops", np.int64),  # rx ring full
        ("queue_drops", np.int64),  # tx queue full
        # the wire model (firmware_sim/wire.py)
        ("wire_model", np.int64),
        ("receive_times", np.int64),  # 1: the socket stamps frames (native.received_at_ns)
        ("bitrate", np.int64),
        ("bus_free_ns", np.int64),
        ("bus_busy_ns", np.int64),  # frame time accumulated, heard and sent
        ("active", np.int64),  # queue row on the wire (-1: none)
        ("active_end_ns", np.int64),
        ("queued", np.int64),  # frames ever queued (FIFO order among equal COB-IDs)
    ]
)
MAILBOX_DT = np.dtype(
    [
        ("seq", np.int64),  # Python: a new request
        ("ack", np.int64),  # the cycle: done with request ``seq``
        ("command", np.int64),
        ("node", np.int64),
        ("slot", np.int64),
        ("arg", np.int64),
        ("value", np.float64),
        ("result", np.int64),
    ]
)

# the transmit queue: frames waiting for the bus (wire.py)
QUEUE_ROWS = 64
QUEUE_DT = np.dtype(
    [
        ("used", np.int64),
        ("order", np.int64),
        ("ready_ns", np.int64),  # not on the bus before this (a delayed TPDO)
        ("cob", np.int64),
        ("dlc", np.int64),
        ("data", np.int64),  # the 8 bytes as one little-endian word
        ("node", np.int64),
        ("kind", np.int64),  # KIND_*
    ]
)
KIND_PDO = 0
KIND_HEARTBEAT = 1
KIND_EMCY = 2
KIND_PYTHON = 3  # SDO answers, boot-up: sent by the Python side

# rings between the cycle and Python: [written, consumed] heads, rows of int64
RING_ROWS = 256
RX_COB, RX_DLC, RX_DATA, RX_TIME_NS, RX_SIZE = 0, 1, 2, 3, 4  # to Python (data: one word)
TX_COB, TX_DLC, TX_DATA, TX_NODE, TX_SIZE = 0, 1, 2, 3, 4  # from Python
EV_KIND, EV_NODE, EV_A, EV_B, EV_SIZE = 0, 1, 2, 3, 4  # events to Python
EV_ERROR_HISTORY = 1  # an EMCY with this error code (EV_A): 0x1003 gets it (a Python object)
EV_STALL = 2  # firmware_sim/stalls.py: EV_NODE the STALL_* kind, EV_A how much, EV_B when (ns)


class SimArrays(NamedTuple):
    """Everything the cycle touches, as one argument."""

    cycle: np.ndarray  # CYCLE_DT (1,)
    mailbox: np.ndarray  # MAILBOX_DT (1,)
    nodes: np.ndarray  # NODE_DT (NODES,)
    obj: np.ndarray  # float64 (NODES, SLOTS)
    obj_min: np.ndarray  # float64 (NODES, SLOTS): the EDS limits, for writes by RPDO
    obj_max: np.ndarray
    machine: np.ndarray  # MACHINE_DT (1,): the drive's CiA 402 state machine
    drive: np.ndarray  # DRIVE_DT (1,)
    sensor: np.ndarray  # SENSOR_DT (1,)
    leg: np.ndarray  # LEG_DT (1,)
    leg_state: np.ndarray  # float64 (2,): angle rad, velocity rad/s
    plant: np.ndarray  # kneectl.plant parameter vector
    tpdo: np.ndarray  # PDO_DT (NODES, MAX_PDOS)
    tpdo_map: np.ndarray  # ENTRY_DT (NODES, MAX_PDOS, MAX_ENTRIES)
    tpdo_run: np.ndarray  # TPDO_RUN_DT (NODES, MAX_PDOS)
    rpdo: np.ndarray
    rpdo_map: np.ndarray
    rpdo_run: np.ndarray  # RPDO_RUN_DT (NODES, MAX_PDOS)
    consumers: np.ndarray  # CONSUMER_DT (NODES, MAX_CONSUMERS)
    routes: np.ndarray  # int64 (COB_IDS,): ROUTE_* bits
    tpdo_staged: np.ndarray  # what Python compiled, taken by COMMAND_TABLES
    tpdo_map_staged: np.ndarray
    rpdo_staged: np.ndarray
    rpdo_map_staged: np.ndarray
    consumers_staged: np.ndarray
    routes_staged: np.ndarray
    queue: np.ndarray  # QUEUE_DT (QUEUE_ROWS,)
    rx_ring: np.ndarray  # int64 (RING_ROWS, RX_SIZE)
    rx_head: np.ndarray  # int64 (2,)
    tx_ring: np.ndarray  # int64 (RING_ROWS, TX_SIZE)
    tx_head: np.ndarray
    events: np.ndarray  # int64 (RING_ROWS, EV_SIZE)
    events_head: np.ndarray
    io: np.ndarray  # uint8 scratch: receive buffer, transmit buffer (native.receive_buffer)
    io_out: np.ndarray
    tx_bytes: np.ndarray  # uint8 (8,): the data of the frame being encoded
    send_addr: np.ndarray  # uint8 sockaddr of the bus (empty for SocketCAN)
    pollfds: np.ndarray  # uint8 (16,): struct pollfd of the socket and wake_fd
    frame: np.ndarray  # int64 (FRAME_SIZE,): kneectl.bus.frames' decoded frame
    batch: np.ndarray  # int64 (CATCH_UP_FRAMES, FRAME_SIZE + 1): frames read behind a SYNC,
    # each with its arrival (column ARRIVED)
    scratch: np.ndarray  # int64 (SCRATCH_SIZE,): timespec and small buffers (SCRATCH_*)


SCRATCH_TIMESPEC = 0  # 2 words: struct timespec (kneectl.bus.native's clock helpers)
SCRATCH_EVENTFD = 2  # 1 word: an eventfd's counter, read or written
SCRATCH_CONSUMERS = 4  # MAX_CONSUMERS words
SCRATCH_SIZE = SCRATCH_CONSUMERS + MAX_CONSUMERS
CATCH_UP_FRAMES = 256  # most frames read behind a SYNC at once (udp's queue holds ~256)
FRAME_WORDS = 11  # kneectl.bus.frames.FRAME_SIZE
ARRIVED = FRAME_WORDS  # batch column: when the frame reached the socket, ns


def new_arrays(io_bytes: int) -> SimArrays:
    """Zeroed arrays (the fields Python sets at build are set by runtime.py)."""
    n, p, e = NODES, MAX_PDOS, MAX_ENTRIES
    arrays = SimArrays(
        cycle=np.zeros(1, CYCLE_DT),
        mailbox=np.zeros(1, MAILBOX_DT),
        nodes=np.zeros(n, NODE_DT),
        obj=np.zeros((n, SLOTS)),
        obj_min=np.full((n, SLOTS), -np.inf),
        obj_max=np.full((n, SLOTS), np.inf),
        machine=np.zeros(1, MACHINE_DT),
        drive=np.zeros(1, DRIVE_DT),
        sensor=np.zeros(1, SENSOR_DT),
        leg=np.zeros(1, LEG_DT),
        leg_state=np.zeros(2),
        plant=np.zeros(0),
        tpdo=np.zeros((n, p), PDO_DT),
        tpdo_map=np.zeros((n, p, e), ENTRY_DT),
        tpdo_run=np.zeros((n, p), TPDO_RUN_DT),
        rpdo=np.zeros((n, p), PDO_DT),
        rpdo_map=np.zeros((n, p, e), ENTRY_DT),
        rpdo_run=np.zeros((n, p), RPDO_RUN_DT),
        consumers=np.zeros((n, MAX_CONSUMERS), CONSUMER_DT),
        routes=np.zeros(COB_IDS, np.int64),
        tpdo_staged=np.zeros((n, p), PDO_DT),
        tpdo_map_staged=np.zeros((n, p, e), ENTRY_DT),
        rpdo_staged=np.zeros((n, p), PDO_DT),
        rpdo_map_staged=np.zeros((n, p, e), ENTRY_DT),
        consumers_staged=np.zeros((n, MAX_CONSUMERS), CONSUMER_DT),
        routes_staged=np.zeros(COB_IDS, np.int64),
        queue=np.zeros(QUEUE_ROWS, QUEUE_DT),
        rx_ring=np.zeros((RING_ROWS, RX_SIZE), np.int64),
        rx_head=np.zeros(2, np.int64),
        tx_ring=np.zeros((RING_ROWS, TX_SIZE), np.int64),
        tx_head=np.zeros(2, np.int64),
        events=np.zeros((RING_ROWS, EV_SIZE), np.int64),
        events_head=np.zeros(2, np.int64),
        io=np.zeros(io_bytes, np.uint8),
        io_out=np.zeros(io_bytes, np.uint8),
        tx_bytes=np.zeros(8, np.uint8),
        send_addr=np.zeros(0, np.uint8),
        pollfds=np.zeros(16, np.uint8),
        frame=np.zeros(FRAME_WORDS, np.int64),
        batch=np.zeros((CATCH_UP_FRAMES, FRAME_WORDS + 1), np.int64),
        scratch=np.zeros(SCRATCH_SIZE, np.int64),
    )
    arrays.consumers["seen_ns"] = -1
    arrays.tpdo_run["last_len"] = -1
    arrays.cycle[0]["active"] = -1
    arrays.cycle[0]["last_sync_ns"] = -1
    return arrays
