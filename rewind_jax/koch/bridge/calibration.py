"""Koch arm calibration: mid-range homing + range-of-motion sweep (LeRobot's current flow, KOCH.md §4.3).

Stored per motor in raw ticks: ``{id, drive_mode, homing_offset, range_min, range_max}``. Homing_Offset
and Drive_Mode live in the motors' EEPROM (written with torque off); the range is kept in software
(the firmware ignores Min/Max limits in modes 4 and 5) and is also written to the limit registers as
storage. The JSON file is ours (``format: rewind-koch-calibration``) or a LeRobot calibration file
(a flat ``{motor: {...}}`` dict), which ``load_calibration`` imports as is.
"""

from __future__ import annotations

import dataclasses
import json
import os
import threading
import time
from typing import Callable

from rewind_jax.files import write_json_atomic

FORMAT = "rewind-koch-calibration"
VERSION = 1
FULL_TURN_JOINTS = ("shoulder_pan", "wrist_roll")  # continuous joints: range 0..4095, not swept
_FIELDS = ("id", "drive_mode", "homing_offset", "range_min", "range_max")


class CalibrationError(ValueError):
    """A malformed calibration file or a failed calibration; the message names the file / joint."""


@dataclasses.dataclass(frozen=True)
class MotorCalibration:
    """One motor: id, drive_mode (0/1 reverse), homing_offset (ticks, signed), range_min/max (ticks)."""

    id: int
    drive_mode: int
    homing_offset: int
    range_min: int
    range_max: int

    def validate(self, where: str) -> None:
        if self.drive_mode not in (0, 1):
            raise CalibrationError(f"{where}: drive_mode {self.drive_mode}, expected 0 or 1")
        if not -1_044_479 <= self.homing_offset <= 1_044_479:
            raise CalibrationError(f"{where}: homing_offset {self.homing_offset} outside +-1044479 ticks")
        if not self.range_min < self.range_max:
            raise CalibrationError(f"{where}: range_min {self.range_min} must be < range_max {self.range_max}")


Calibration = dict[str, MotorCalibration]


def default_calibration(motors: dict[str, int]) -> Calibration:
    """Identity calibration (no offset, full 0..4095 range) for ``motors`` name -> id."""
    return {n: MotorCalibration(i, 0, 0, 0, 4095) for n, i in motors.items()}


def save_calibration(path: str | os.PathLike, cal: Calibration, arm_kind: str = "") -> None:
    """Write ``cal`` as JSON (atomic rename)."""
    path = os.fspath(path)
    doc = {"format": FORMAT, "version": VERSION, "arm": arm_kind,
           "motors": {n: dataclasses.asdict(c) for n, c in cal.items()}}
    write_json_atomic(path, doc, sort_keys=False, newline=False)


def load_calibration(path: str | os.PathLike, joints=None) -> Calibration:
    """Read our JSON or a LeRobot calibration JSON; ``joints`` (names) checks every joint is present."""
    path = os.fspath(path)
    try:
        with open(path) as f:
            doc = json.load(f)
    except FileNotFoundError:
        raise
    except (OSError, json.JSONDecodeError) as e:
        raise CalibrationError(f"{path}: not a readable JSON calibration file ({e})") from e
    if not isinstance(doc, dict):
        raise CalibrationError(f"{path}: expected a JSON object, got {type(doc).__name__}")
    if doc.get("format") == FORMAT:
        if int(doc.get("version", 0)) > VERSION:
            raise CalibrationError(f"{path}: version {doc['version']} is newer than supported {VERSION}")
        motors = doc.get("motors")
    elif "homing_offset" in doc and isinstance(doc.get("homing_offset"), list):
        raise CalibrationError(f"{path}: this is a legacy (pre-June-2025) LeRobot calibration (lists per field); "
                               "only the current per-motor format is supported")
    else:
        motors = doc  # LeRobot: {motor_name: {id, drive_mode, homing_offset, range_min, range_max}}
    if not isinstance(motors, dict) or not motors:
        raise CalibrationError(f"{path}: no motors found (expected {{name: {{{', '.join(_FIELDS)}}}}})")
    cal: Calibration = {}
    for name, m in motors.items():
        where = f"{path}: motor {name!r}"
        if not isinstance(m, dict):
            raise CalibrationError(f"{where}: expected an object, got {type(m).__name__}")
        missing = [k for k in _FIELDS if k not in m]
        if missing:
            raise CalibrationError(f"{where}: missing field(s) {missing}")
        try:
            c = MotorCalibration(*(int(m[k]) for k in _FIELDS))
        except (TypeError, ValueError) as e:
            raise CalibrationError(f"{where}: non-integer field ({e})") from e
        c.validate(where)
        cal[name] = c
    if joints is not None:
        absent = [j for j in joints if j not in cal]
        if absent:
            raise CalibrationError(f"{path}: joints {absent} missing (has {sorted(cal)})")
    return cal


def _enter_pressed() -> Callable[[], bool]:
    """A done() predicate that turns True once the user presses Enter (stdin read in a thread)."""
    ev = threading.Event()

    def wait():
        try:
            input()
        except EOFError:
            pass
        ev.set()

    threading.Thread(target=wait, daemon=True).start()
    return ev.is_set


def calibrate(arm, prompt: Callable[[str], object] = input, done: Callable[[], bool] | None = None,
              poll_s: float = 0.02, retries: int = 5, max_s: float = 600.0) -> Calibration:
    """Run the homing + range-of-motion procedure on ``arm`` (an arm.Arm) and write it to the motors.

    ``prompt(message)`` must return once the operator has done what it asks (default: wait for Enter);
    ``done()`` ends the range sweep (default: Enter). The sweep polls Present_Position every ``poll_s``
    seconds with ``retries``. Returns the calibration (also installed as ``arm.calibration``).
    """
    bus, motors = arm.bus, arm.motors  # motors: name -> id
    ids = list(motors.values())
    full_turn = [n for n in FULL_TURN_JOINTS if n in motors]
    # 1-2: torque off, extended position everywhere, leader elbow reversed
    bus.write_all("Torque_Enable", {i: 0 for i in ids}, retries)
    bus.write_all("Operating_Mode", {i: 4 for i in ids}, retries)
    drive = {n: int(arm.kind == "leader" and n == "elbow_flex") for n in motors}
    bus.write_all("Drive_Mode", {motors[n]: d for n, d in drive.items()}, retries)
    # 3: half-turn homing: the mid-range pose reads 2047
    prompt(f"[{arm.name}] Move every joint of the {arm.kind} arm to the middle of its range, then press Enter.")
    bus.write_all("Homing_Offset", {i: 0 for i in ids}, retries)
    bus.write_all("Min_Position_Limit", {i: 0 for i in ids}, retries)
    bus.write_all("Max_Position_Limit", {i: 4095 for i in ids}, retries)
    raw = bus.sync_read_values("Present_Position", ids, retries)
    offsets = {i: 2047 - raw[i] for i in ids}
    bus.write_all("Homing_Offset", offsets, retries)
    # 4: range of motion
    swept = [n for n in motors if n not in full_turn]
    prompt(f"[{arm.name}] Move joints {swept} through their whole range; press Enter when done.")
    done = done or _enter_pressed()
    pos = bus.sync_read_values("Present_Position", ids, retries)
    lo, hi = dict(pos), dict(pos)
    t_end = time.monotonic() + max_s
    while not done():
        if time.monotonic() > t_end:
            raise CalibrationError(f"[{arm.name}] range recording did not end within {max_s} s")
        time.sleep(poll_s)
        pos = bus.sync_read_values("Present_Position", ids, retries)
        for i, v in pos.items():
            lo[i], hi[i] = min(lo[i], v), max(hi[i], v)
    flat = [n for n in swept if lo[motors[n]] == hi[motors[n]]]
    if flat:
        raise CalibrationError(f"[{arm.name}] joints {flat} did not move during the range recording "
                               "(min == max); move every joint end to end and retry")
    cal: Calibration = {}
    for n, i in motors.items():
        rmin, rmax = (0, 4095) if n in full_turn else (lo[i], hi[i])
        cal[n] = MotorCalibration(i, drive[n], offsets[i], rmin, rmax)
    write_calibration(arm, cal, retries)
    arm.calibration = cal
    return cal


def write_calibration(arm, cal: Calibration, retries: int = 5) -> None:
    """Write Homing_Offset, Drive_Mode and Min/Max limits (storage only in modes 4/5) with torque off."""
    bus = arm.bus
    ids = [c.id for c in cal.values()]
    bus.write_all("Torque_Enable", {i: 0 for i in ids}, retries)
    for c in cal.values():
        bus.write(c.id, "Drive_Mode", c.drive_mode, retries)
        bus.write(c.id, "Homing_Offset", c.homing_offset, retries)
        bus.write(c.id, "Min_Position_Limit", max(c.range_min, 0), retries)
        bus.write(c.id, "Max_Position_Limit", min(max(c.range_max, 0), 4095), retries)


def motors_match(arm, cal: Calibration, retries: int = 5) -> bool:
    """True if the motors' EEPROM holds ``cal`` (Homing_Offset and Drive_Mode)."""
    ids = [c.id for c in cal.values()]
    off = arm.bus.sync_read_values("Homing_Offset", ids, retries)
    dm = arm.bus.sync_read_values("Drive_Mode", ids, retries)
    return all(off[c.id] == c.homing_offset and (dm[c.id] & 1) == c.drive_mode for c in cal.values())
