"""A fake SFTB rig on a python-can bus, for the bridge tests (not part of the product).

The rig's physics is the product's stand-in rig, :class:`sftb_sim.fake_rig.RigPhysics` (not
the twin) at Table 1: each command frame is decoded and applied (the plant advances one
period), and every ``period_s`` the
rig sends the current load-cell sample in a frame, with a garbage frame mixed in after
every ``garbage_every`` samples.  It encodes and decodes its frames with :mod:`struct`
and ``int.to_bytes``, independently of the bridge's codec, in the layout :data:`LAYOUT`
(pass :func:`bridge_parameters` to the bridge).

python-can's ``virtual`` interface connects buses of one process only, so the rig runs in
a thread of the test process, next to the bridge.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections import Counter

import can

from sftb_sim.fake_rig import RigPhysics
from sftb_sim.plant import PlantParameters

#: Frame layouts and calibration shared by the rig and the bridge under test.
LAYOUT = {
    "load_id": 0x100,  # 8 bytes, int24 little-endian at byte 2, 0.01 mV per count
    "load_mv_per_count": 0.01,
    "command_id": 0x200,  # 4 bytes, int32 big-endian at byte 0, 1e-7 V per count
    "command_v_per_count": 1e-7,
    "pressure_gain": 100.0,  # Pa per mV
    "pressure_offset": -50.0,  # Pa
    "p_min": -2.0e5,
    "p_max": 2.0e5,
    "command_raw_min": -0.01,  # V
    "command_raw_max": 0.01,
}
CALIBRATION_KEYS = (
    "pressure_gain",
    "pressure_offset",
    "p_min",
    "p_max",
    "command_raw_min",
    "command_raw_max",
)
FOREIGN_ID = 0x123
GARBAGE_KINDS = ("foreign", "bad_length", "out_of_range", "bad_frame", "error_frame", "extended")
INT24_MAX = (1 << 23) - 1


def bridge_parameters() -> dict[str, object]:
    """The ``sftb-bridge`` parameters matching :data:`LAYOUT`."""
    return {
        "load_frame_id": LAYOUT["load_id"],
        "load_frame_length": 8,
        "load_frame_byte_offset": 2,
        "load_frame_bits": 24,
        "load_frame_signed": True,
        "load_frame_byte_order": "little",
        "load_frame_scale": LAYOUT["load_mv_per_count"],
        "command_frame_id": LAYOUT["command_id"],
        "command_frame_length": 4,
        "command_frame_byte_offset": 0,
        "command_frame_bits": 32,
        "command_frame_signed": True,
        "command_frame_byte_order": "big",
        "command_frame_scale": LAYOUT["command_v_per_count"],
        **{k: LAYOUT[k] for k in CALIBRATION_KEYS},
    }


def pressure_of_count(count: int) -> float:
    """What the bridge must publish for a load-cell count [Pa] (the calibration)."""
    return count * LAYOUT["load_mv_per_count"] * LAYOUT["pressure_gain"] + LAYOUT["pressure_offset"]


class FakeRig:
    """The rig: a thread answering command frames and sending load-cell frames.

    Parameters
    ----------
    bus : can.BusABC
        The rig's end of the bus (e.g. ``can.Bus(interface="virtual", channel=...)``).
    period_s : float
        Sample period [s].
    garbage_every : int
        A garbage frame after every this many samples (0: none).
    seed : int
        Noise seed of the rig.

    Attributes
    ----------
    sent_counts : list of int
        Load-cell counts of the valid frames sent, in order.
    command_counts : list of int
        Counts of the command frames received, in order (0 = the safe value 0 V).
    garbage : collections.Counter
        Garbage frames sent, by kind (:data:`GARBAGE_KINDS`).
    silent : threading.Event
        Set it to stop sending samples (the rig goes quiet), clear it to resume.
    """

    def __init__(
        self, bus: can.BusABC, period_s: float = 0.002, garbage_every: int = 3, seed: int = 0
    ) -> None:
        self.bus = bus
        self.period_s = period_s
        self.garbage_every = garbage_every
        self.physics = RigPhysics(PlantParameters(), period_s, seed=seed)
        self.sent_counts: list[int] = []
        self.command_counts: list[int] = []
        self.bad_commands = 0
        self.garbage: Counter[str] = Counter()
        self.silent = threading.Event()
        self._kinds = itertools.cycle(GARBAGE_KINDS)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fake-rig", daemon=True)

    def start(self) -> None:
        """Start the rig thread."""
        self._thread.start()

    def stop(self) -> None:
        """Stop the rig thread (the bus stays open)."""
        self._stop.set()
        self._thread.join(timeout=5.0)

    def snapshot(self) -> tuple[list[int], list[int], Counter]:
        """Copies of ``sent_counts``, ``command_counts`` and ``garbage``."""
        with self._lock:
            return list(self.sent_counts), list(self.command_counts), Counter(self.garbage)

    def _on_frame(self, msg: can.Message) -> None:
        if msg.arbitration_id != LAYOUT["command_id"] or len(msg.data) != 4:
            with self._lock:
                self.bad_commands += 1
            return
        count = int.from_bytes(bytes(msg.data), "big", signed=True)
        with self._lock:
            self.command_counts.append(count)
        self.physics.step(count * LAYOUT["command_v_per_count"])

    def _send_sample(self) -> None:
        mv = (self.physics.sensed_pa() - LAYOUT["pressure_offset"]) / LAYOUT["pressure_gain"]
        count = max(-INT24_MAX - 1, min(INT24_MAX, round(mv / LAYOUT["load_mv_per_count"])))
        data = bytes([0xA5, 0x5A]) + count.to_bytes(3, "little", signed=True) + bytes(3)
        msg = can.Message(arbitration_id=LAYOUT["load_id"], is_extended_id=False, data=data)
        self.bus.send(msg)
        with self._lock:
            self.sent_counts.append(count)
            due = self.garbage_every and len(self.sent_counts) % self.garbage_every == 0
        if due:
            self._send_garbage(next(self._kinds))

    def _send_garbage(self, kind: str) -> None:
        load_id = LAYOUT["load_id"]
        if kind == "foreign":
            msg = can.Message(arbitration_id=FOREIGN_ID, is_extended_id=False, data=bytes(8))
        elif kind == "bad_length":
            msg = can.Message(arbitration_id=load_id, is_extended_id=False, data=bytes(5))
        elif kind == "out_of_range":  # the largest count: far above p_max
            data = bytes(2) + INT24_MAX.to_bytes(3, "little", signed=True) + bytes(3)
            msg = can.Message(arbitration_id=load_id, is_extended_id=False, data=data)
        elif kind == "bad_frame":
            msg = can.Message(arbitration_id=load_id, is_extended_id=False, is_remote_frame=True)
        elif kind == "error_frame":
            msg = can.Message(arbitration_id=0, is_error_frame=True)
        else:  # the load-cell id as a 29-bit identifier: another frame
            msg = can.Message(arbitration_id=load_id, is_extended_id=True, data=bytes(8))
        self.bus.send(msg)
        with self._lock:
            self.garbage[kind] += 1

    def _run(self) -> None:
        next_s = time.monotonic()
        while not self._stop.is_set():
            wait_s = next_s - time.monotonic()
            msg = self.bus.recv(timeout=max(wait_s, 0.0))
            if msg is not None:
                self._on_frame(msg)
                continue
            if time.monotonic() >= next_s:
                if not self.silent.is_set():
                    self._send_sample()
                next_s += self.period_s
                if next_s < time.monotonic():  # late: do not burst to catch up
                    next_s = time.monotonic() + self.period_s
