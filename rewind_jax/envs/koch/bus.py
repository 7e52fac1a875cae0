"""One Dynamixel Protocol 2.0 bus on pyserial, plus the per-model control tables (KOCH.md §3, §8).

A bus owns one serial port (one arm: IDs 1..6). Every transaction takes the bus lock, drops stale
input, transmits, and reads until the replies it expects have arrived or a per-transaction deadline
passes. Retries are a policy of the caller (``retries=``), defaulting to ``BusConfig.retries``.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from typing import Protocol as _Protocol

from rewind_jax.envs.koch import protocol as P
from rewind_jax.envs.koch.protocol import (BusTimeout, CorruptReply, DynamixelError, HardwareError,  # noqa: F401
                                           ProtocolError)


# ---------------------------------------------------------------------------------------------
# Control tables
@dataclasses.dataclass(frozen=True)
class Register:
    """One control-table item: byte address, size in bytes, two's-complement signedness, writability."""

    addr: int
    size: int
    signed: bool = False
    writable: bool = True

    @property
    def eeprom(self) -> bool:
        """EEPROM items (addr < 64) can be written only with torque off."""
        return self.addr < 64


def _common_registers() -> dict[str, Register]:
    R = Register
    return {
        "Model_Number": R(0, 2, writable=False),
        "Firmware_Version": R(6, 1, writable=False),
        "ID": R(7, 1),
        "Baud_Rate": R(8, 1),
        "Return_Delay_Time": R(9, 1),
        "Drive_Mode": R(10, 1),
        "Operating_Mode": R(11, 1),
        "Homing_Offset": R(20, 4, signed=True),
        "Temperature_Limit": R(31, 1),
        "Max_Voltage_Limit": R(32, 2),
        "Min_Voltage_Limit": R(34, 2),
        "PWM_Limit": R(36, 2),
        "Velocity_Limit": R(44, 4),
        "Max_Position_Limit": R(48, 4),
        "Min_Position_Limit": R(52, 4),
        "Shutdown": R(63, 1),
        "Torque_Enable": R(64, 1),
        "LED": R(65, 1),
        "Status_Return_Level": R(68, 1),
        "Hardware_Error_Status": R(70, 1, writable=False),
        "Velocity_I_Gain": R(76, 2),
        "Velocity_P_Gain": R(78, 2),
        "Position_D_Gain": R(80, 2),
        "Position_I_Gain": R(82, 2),
        "Position_P_Gain": R(84, 2),
        "Feedforward_2nd_Gain": R(88, 2),
        "Feedforward_1st_Gain": R(90, 2),
        "Bus_Watchdog": R(98, 1, signed=True),
        "Goal_PWM": R(100, 2, signed=True),
        "Goal_Velocity": R(104, 4, signed=True),
        "Profile_Acceleration": R(108, 4),
        "Profile_Velocity": R(112, 4),
        "Goal_Position": R(116, 4, signed=True),
        "Realtime_Tick": R(120, 2, writable=False),
        "Moving": R(122, 1, writable=False),
        "Moving_Status": R(123, 1, writable=False),
        "Present_PWM": R(124, 2, signed=True, writable=False),
        "Present_Velocity": R(128, 4, signed=True, writable=False),
        "Present_Position": R(132, 4, signed=True, writable=False),
        "Velocity_Trajectory": R(136, 4, signed=True, writable=False),
        "Position_Trajectory": R(140, 4, signed=True, writable=False),
        "Present_Input_Voltage": R(144, 2, writable=False),
        "Present_Temperature": R(146, 1, writable=False),
    }


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """A servo model: model number (addr 0), control table, factory defaults, supported operating modes."""

    name: str
    number: int
    registers: dict[str, Register]
    defaults: dict[str, int]
    modes: frozenset[int]

    def reg(self, name: str) -> Register:
        try:
            return self.registers[name]
        except KeyError:
            raise KeyError(f"model {self.name} has no register {name!r}"
                           f"{' (the XL430 has no current registers; 126 is Present_Load)' if 'Current' in name else ''}"
                           ) from None


def _xl430() -> ModelSpec:
    regs = _common_registers()
    regs["Present_Load"] = Register(126, 2, signed=True, writable=False)  # 0.1 %; no current sensing on XL430
    defaults = dict(Model_Number=1060, Firmware_Version=46, ID=1, Baud_Rate=1, Return_Delay_Time=250, Drive_Mode=0,
                    Operating_Mode=3, Temperature_Limit=72, Max_Voltage_Limit=140, Min_Voltage_Limit=60,
                    PWM_Limit=885, Velocity_Limit=265, Max_Position_Limit=4095, Min_Position_Limit=0, Shutdown=52,
                    Status_Return_Level=2, Velocity_I_Gain=1000, Velocity_P_Gain=100, Position_D_Gain=4000,
                    Position_I_Gain=0, Position_P_Gain=640, Present_Input_Voltage=120, Present_Temperature=30)
    return ModelSpec("xl430-w250", 1060, regs, defaults, frozenset({1, 3, 4, 16}))


def _xl330(name: str, number: int, vel_limit: int, gains: dict[str, int]) -> ModelSpec:
    regs = _common_registers()
    regs["Current_Limit"] = Register(38, 2)
    regs["Goal_Current"] = Register(102, 2, signed=True)
    regs["Present_Current"] = Register(126, 2, signed=True, writable=False)  # 1 mA
    defaults = dict(Model_Number=number, Firmware_Version=46, ID=1, Baud_Rate=1, Return_Delay_Time=250, Drive_Mode=0,
                    Operating_Mode=3, Temperature_Limit=70, Max_Voltage_Limit=70, Min_Voltage_Limit=35,
                    PWM_Limit=885, Current_Limit=1750, Velocity_Limit=vel_limit, Max_Position_Limit=4095,
                    Min_Position_Limit=0, Shutdown=53, Status_Return_Level=2, Present_Input_Voltage=50,
                    Present_Temperature=30, **gains)
    return ModelSpec(name, number, regs, defaults, frozenset({0, 1, 3, 4, 5, 16}))


MODELS: dict[str, ModelSpec] = {
    "xl430-w250": _xl430(),
    "xl330-m288": _xl330("xl330-m288", 1200, 445, dict(Velocity_I_Gain=1600, Velocity_P_Gain=180, Position_D_Gain=0,
                                                       Position_I_Gain=0, Position_P_Gain=400)),
    "xl330-m077": _xl330("xl330-m077", 1190, 1620, dict(Velocity_I_Gain=400, Velocity_P_Gain=40, Position_D_Gain=0,
                                                        Position_I_Gain=400, Position_P_Gain=400)),
}
MODEL_BY_NUMBER = {m.number: m for m in MODELS.values()}
OPERATING_MODES = {"current": 0, "velocity": 1, "position": 3, "extended_position": 4,
                   "current_based_position": 5, "pwm": 16}
BAUD_VALUES = {9600: 0, 57600: 1, 115200: 2, 1_000_000: 3, 2_000_000: 4, 3_000_000: 5, 4_000_000: 6}


# ---------------------------------------------------------------------------------------------
class Transport(_Protocol):
    """What the bus needs from a port: pyserial.Serial, or simulator.LoopbackTransport in unit tests."""

    def write(self, data: bytes) -> int | None: ...
    def read(self, n: int) -> bytes: ...
    def reset_input_buffer(self) -> None: ...
    @property
    def in_waiting(self) -> int: ...
    def close(self) -> None: ...


@dataclasses.dataclass(frozen=True)
class BusConfig:
    """Serial bus settings."""

    port: str = "/dev/ttyACM0"
    """Serial device; on a real rig pin it by /dev/serial/by-id/... (ttyACM order is not stable)."""
    baudrate: int = 1_000_000
    """Line rate in bit/s; the Koch runs at 1 Mbps (Baud_Rate register value 3)."""
    timeout_s: float = 0.01
    """Per-transaction deadline in seconds for all expected replies (KOCH.md §5: ~5 ms of wire + USB time
    at 1 Mbps; a missing reply costs this much of the 33 ms tick)."""
    retries: int = 0
    """Default retries per transaction (LeRobot: 0 per control tick, 5 while calibrating / disconnecting)."""
    read_poll_s: float = 0.002
    """pyserial read timeout per poll while waiting for bytes, in seconds."""

    def __post_init__(self):
        if self.baudrate not in BAUD_VALUES:
            raise ValueError(f"BusConfig.baudrate: {self.baudrate} is not a Dynamixel baud rate ({sorted(BAUD_VALUES)})")
        if not self.timeout_s > 0:
            raise ValueError(f"BusConfig.timeout_s: expected > 0 seconds, got {self.timeout_s}")
        if self.retries < 0:
            raise ValueError(f"BusConfig.retries: expected >= 0, got {self.retries}")


@dataclasses.dataclass
class BusStats:
    """Counters and time spent in the codec (encode + framing/decoding), seconds."""

    transactions: int = 0
    retries: int = 0
    timeouts: int = 0
    bad_packets: int = 0
    codec_s: float = 0.0


@dataclasses.dataclass
class SyncReadResult:
    """Partial result of a SYNC READ: ``values`` id -> int for the motors that answered, ``errors``
    id -> exception (BusTimeout / CorruptReply / ProtocolError) for those that did not, ``alerts`` the
    ids whose status had the Alert bit (their value is still valid)."""

    values: dict[int, int]
    errors: dict[int, DynamixelError]
    alerts: set[int]

    @property
    def ok(self) -> bool:
        return not self.errors


class DynamixelBus:
    """Protocol 2.0 client on one serial port.

    ``models`` maps motor id -> model name (a key of MODELS) so registers are looked up per model;
    ``transport`` overrides opening ``config.port`` with pyserial (tests, custom ports).
    """

    def __init__(self, config: BusConfig, models: dict[int, str], transport: Transport | None = None):
        for i, m in models.items():
            if m not in MODELS:
                raise ValueError(f"bus {config.port}: motor id {i} has unknown model {m!r} (known: {sorted(MODELS)})")
            if not 0 <= i <= P.MAX_ID:
                raise ValueError(f"bus {config.port}: motor id {i} outside 0..{P.MAX_ID}")
        self.config = config
        self.models = {i: MODELS[m] for i, m in models.items()}
        self.port_name = config.port
        self.lock = threading.Lock()
        self.stats = BusStats()
        if transport is None:
            transport = _open_serial(config)
        self._t = transport
        self._framer = P.Framer()

    # -- lifecycle ---------------------------------------------------------------------------------
    def close(self) -> None:
        with self.lock:
            try:
                self._t.close()
            except Exception:  # closing twice or a vanished device must not mask the caller's error
                pass

    def __enter__(self) -> "DynamixelBus":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- registers ---------------------------------------------------------------------------------
    def register(self, motor_id: int, name: str) -> Register:
        if motor_id not in self.models:
            raise KeyError(f"bus {self.port_name}: motor id {motor_id} is not on this bus (ids {sorted(self.models)})")
        return self.models[motor_id].reg(name)

    def _common_register(self, name: str, ids) -> Register:
        regs = {self.register(i, name) for i in ids}
        if len(regs) != 1:
            raise ValueError(f"bus {self.port_name}: register {name!r} differs between models of ids {list(ids)}")
        return regs.pop()

    # -- transactions --------------------------------------------------------------------------------
    def _transact(self, packet: bytes, expect: list[int], what: str) -> dict[int, P.Packet | P.BadPacket]:
        """Send ``packet``; collect the first status (or BadPacket) per id in ``expect`` until the deadline."""
        t = self._t
        t.reset_input_buffer()  # a late reply from the previous transaction must not be taken for this one
        self._framer.clear()
        t.write(packet)
        self.stats.transactions += 1
        got: dict[int, P.Packet | P.BadPacket] = {}
        if not expect:
            return got
        want = set(expect)
        deadline = time.monotonic() + self.config.timeout_s
        while True:
            n = max(self._framer.needed(), t.in_waiting)
            data = t.read(n)
            if data:
                c0 = time.perf_counter()
                frames = self._framer.feed(data)
                self.stats.codec_s += time.perf_counter() - c0
                for fr in frames:
                    if isinstance(fr, P.BadPacket):
                        self.stats.bad_packets += 1
                        if fr.motor_id in want and fr.motor_id not in got:
                            got[fr.motor_id] = fr  # a later good copy may still replace it
                    elif fr.is_status and fr.motor_id in want:
                        if not isinstance(got.get(fr.motor_id), P.Packet):
                            got[fr.motor_id] = fr
                if all(isinstance(got.get(i), P.Packet) for i in want):
                    return got
            if time.monotonic() >= deadline:
                self.stats.timeouts += 1
                return got

    def _single(self, motor_id: int, packet: bytes, what: str, retries: int | None,
                allow_alert: bool = False) -> P.Packet:
        """A unicast transaction with retries; raises the typed error of the last attempt, or
        HardwareError (addr 70 read back) when the reply has the Alert bit and not ``allow_alert``."""
        attempts = 1 + (self.config.retries if retries is None else retries)
        err: DynamixelError | None = None
        with self.lock:
            for a in range(attempts):
                if a:
                    self.stats.retries += 1
                got = self._transact(packet, [motor_id], what).get(motor_id)
                if isinstance(got, P.Packet):
                    err = self._status_error(got, what)
                    if err is None or isinstance(err, HardwareError):
                        break
                elif isinstance(got, P.BadPacket):
                    err = CorruptReply([motor_id], self.port_name, f"{got.reason} ({what})")
                else:
                    err = BusTimeout([motor_id], self.port_name, what)
            else:
                raise err  # type: ignore[misc]
            if isinstance(err, HardwareError) and not allow_alert:
                raise self._hardware_error(motor_id)
        return got  # type: ignore[return-value]

    def _status_error(self, pk: P.Packet, what: str) -> DynamixelError | None:
        if pk.error_code:
            return ProtocolError(pk.motor_id, pk.error_code, self.port_name, what)
        if pk.alert:
            return HardwareError(pk.motor_id, -1, self.port_name)
        return None

    def _hardware_error(self, motor_id: int) -> HardwareError:
        """Read Hardware_Error_Status (addr 70) of a motor that raised the Alert bit (caller holds no lock)."""
        pk = self._transact(P.read_packet(motor_id, 70, 1), [motor_id], "Hardware_Error_Status").get(motor_id)
        bits = pk.params[0] if isinstance(pk, P.Packet) and len(pk.params) == 1 else -1
        return HardwareError(motor_id, bits, self.port_name)

    # -- instructions --------------------------------------------------------------------------------
    def ping(self, motor_id: int, retries: int | None = None) -> tuple[int, int]:
        """PING one motor; returns (model_number, firmware_version)."""
        pk = self._single(motor_id, P.ping_packet(motor_id), "PING", retries)
        if len(pk.params) != 3:
            raise CorruptReply([motor_id], self.port_name, f"PING reply has {len(pk.params)} params, expected 3")
        return pk.params[0] | (pk.params[1] << 8), pk.params[2]

    def read_raw(self, motor_id: int, addr: int, size: int, retries: int | None = None) -> bytes:
        pk = self._single(motor_id, P.read_packet(motor_id, addr, size), f"READ addr {addr} len {size}", retries)
        if len(pk.params) != size:
            raise CorruptReply([motor_id], self.port_name, f"READ addr {addr}: {len(pk.params)} bytes, expected {size}")
        return pk.params

    def read(self, motor_id: int, name: str, retries: int | None = None) -> int:
        """READ one register by name (decoded with the register's size and sign)."""
        r = self.register(motor_id, name)
        return P.bytes_to_int(self.read_raw(motor_id, r.addr, r.size, retries), r.signed)

    def write_raw(self, motor_id: int, addr: int, data: bytes, retries: int | None = None) -> None:
        self._single(motor_id, P.write_packet(motor_id, addr, data), f"WRITE addr {addr}", retries)

    def write(self, motor_id: int, name: str, value: int, retries: int | None = None) -> None:
        """WRITE one register by name and wait for its status packet."""
        r = self._writable(self.register(motor_id, name), name)
        self.write_raw(motor_id, r.addr, P.int_to_bytes(value, r.size), retries)

    def _writable(self, r: Register, name: str) -> Register:
        if not r.writable:
            raise ValueError(f"bus {self.port_name}: register {name!r} is read-only")
        return r

    def reboot(self, motor_id: int, retries: int | None = None) -> None:
        """REBOOT: clears a latched hardware error; the motor comes back with RAM at defaults, torque off."""
        self._single(motor_id, P.reboot_packet(motor_id), "REBOOT", retries, allow_alert=True)

    def sync_read(self, name: str, ids=None, retries: int | None = None) -> SyncReadResult:
        """SYNC READ one register from ``ids`` (default: all); retries re-ask only the ids still missing."""
        ids = list(self.models) if ids is None else list(ids)
        r = self._common_register(name, ids)
        return self._group_read({i: r for i in ids}, lambda todo: P.sync_read_packet(r.addr, r.size, todo),
                                f"SYNC READ {name}", retries)

    def bulk_read(self, names: dict[int, str], retries: int | None = None) -> SyncReadResult:
        """BULK READ: a different register per motor in one transaction (``names`` id -> register name,
        e.g. the grippers' Present_Current with the other joints' Present_Position); the result and the
        retries are SYNC READ's (only the ids still missing are asked again)."""
        regs = {i: self.register(i, n) for i, n in names.items()}
        return self._group_read(regs, lambda todo: P.bulk_read_packet([(i, regs[i].addr, regs[i].size) for i in todo]),
                                "BULK READ " + ", ".join(f"{i}:{n}" for i, n in names.items()), retries)

    def _group_read(self, regs: dict[int, Register], packet, what: str, retries: int | None) -> SyncReadResult:
        """One status per id of ``regs`` (id -> register) to ``packet(ids)``; the decoding and the retries of
        SYNC READ and BULK READ (a Protocol error is final; timeouts and corrupt replies are asked again)."""
        ids = list(regs)
        attempts = 1 + (self.config.retries if retries is None else retries)
        values: dict[int, int] = {}
        errors: dict[int, DynamixelError] = {}
        alerts: set[int] = set()
        todo = ids
        with self.lock:
            for a in range(attempts):
                if a:
                    self.stats.retries += 1
                c0 = time.perf_counter()
                pkt = packet(todo)
                self.stats.codec_s += time.perf_counter() - c0
                got = self._transact(pkt, todo, what)
                c0 = time.perf_counter()
                for i in todo:
                    pk, r = got.get(i), regs[i]
                    if isinstance(pk, P.Packet):
                        if pk.error_code:
                            errors[i] = ProtocolError(i, pk.error_code, self.port_name, what)
                        elif len(pk.params) != r.size:
                            errors[i] = CorruptReply([i], self.port_name, f"{len(pk.params)} bytes, expected {r.size}")
                        else:
                            values[i] = P.bytes_to_int(pk.params, r.signed)
                            errors.pop(i, None)
                            if pk.alert:
                                alerts.add(i)
                    elif isinstance(pk, P.BadPacket):
                        errors[i] = CorruptReply([i], self.port_name, f"{pk.reason} ({what})")
                    else:
                        errors[i] = BusTimeout([i], self.port_name, what)
                self.stats.codec_s += time.perf_counter() - c0
                todo = [i for i in ids if i in errors and not isinstance(errors[i], ProtocolError)]
                if not todo:
                    break
        return SyncReadResult(values, errors, alerts)

    def sync_read_values(self, name: str, ids=None, retries: int | None = None) -> dict[int, int]:
        """SYNC READ that raises on any missing id: BusTimeout (all missing ids), else the first error;
        and HardwareError (with addr 70 read back) for a motor whose Alert bit is set."""
        return self._values_or_raise(self.sync_read(name, ids, retries), f"SYNC READ {name}")

    def bulk_read_values(self, names: dict[int, str], retries: int | None = None) -> dict[int, int]:
        """BULK READ that raises as ``sync_read_values`` does."""
        return self._values_or_raise(self.bulk_read(names, retries), "BULK READ")

    def _values_or_raise(self, res: SyncReadResult, what: str) -> dict[int, int]:
        if res.errors:
            timeouts = [i for i, e in res.errors.items() if isinstance(e, BusTimeout)]
            if timeouts:
                raise BusTimeout(timeouts, self.port_name, what)
            raise next(iter(res.errors.values()))
        if res.alerts:
            with self.lock:
                raise self._hardware_error(min(res.alerts))
        return res.values

    def sync_write(self, name: str, values: dict[int, int]) -> None:
        """SYNC WRITE one register to several motors (no reply)."""
        if not values:
            return
        r = self._writable(self._common_register(name, values), name)
        self._send_no_reply(
            lambda: P.sync_write_packet(r.addr, r.size, {i: P.int_to_bytes(v, r.size) for i, v in values.items()}),
            f"SYNC WRITE {name}")

    def bulk_write(self, values: dict[int, tuple[str, int]]) -> None:
        """BULK WRITE: a different register per motor in one packet (``values`` id -> (register name,
        value)); no reply, as SYNC WRITE."""
        if not values:
            return
        regs = {i: self._writable(self.register(i, name), name) for i, (name, _) in values.items()}
        self._send_no_reply(
            lambda: P.bulk_write_packet([(i, r.addr, P.int_to_bytes(values[i][1], r.size)) for i, r in regs.items()]),
            "BULK WRITE")

    def _send_no_reply(self, build, what: str) -> None:
        """Encode (timed as codec) and send a packet no motor answers (SYNC / BULK WRITE)."""
        c0 = time.perf_counter()
        pkt = build()
        self.stats.codec_s += time.perf_counter() - c0
        with self.lock:
            self._transact(pkt, [], what)

    def write_all(self, name: str, values: dict[int, int], retries: int | None = None) -> None:
        """Acknowledged WRITE per motor (configuration path: each write waits for its status)."""
        for i, v in values.items():
            self.write(i, name, v, retries)


def _open_serial(config: BusConfig):
    try:
        import serial
    except ImportError as e:  # pragma: no cover - pyserial is a declared dependency
        raise ImportError("the Koch bridge needs pyserial (pip install pyserial)") from e
    try:
        return serial.Serial(config.port, config.baudrate, timeout=config.read_poll_s, write_timeout=1.0)
    except serial.SerialException as e:
        hint = " (add your user to the 'dialout' group or chmod 666 the device)" if "ermission" in str(e) else ""
        raise DynamixelError(f"cannot open serial port {config.port!r} at {config.baudrate} baud: {e}{hint}") from e
