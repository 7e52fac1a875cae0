"""DynamixelBus against the pty simulator: instructions, firmware rules, and every injected fault."""

import time

import pytest

from rewind_jax.envs.koch import protocol as P
from rewind_jax.envs.koch.bus import MODELS, BusConfig, DynamixelBus
from rewind_jax.envs.koch.simulator import (FOLLOWER_MODELS, LoopbackTransport, PtySimulator, SimChain, arm_chain)


@pytest.fixture
def sim():
    with PtySimulator(arm_chain("follower")) as s:
        yield s


@pytest.fixture
def bus(sim):
    b = DynamixelBus(BusConfig(port=sim.port, timeout_s=0.1), FOLLOWER_MODELS)  # generous: CI machines are loaded
    yield b
    b.close()


def test_ping_read_write_over_pty(sim, bus):
    assert [bus.ping(i)[0] for i in range(1, 7)] == [1060, 1060, 1200, 1200, 1200, 1200]
    assert bus.read(1, "Return_Delay_Time") == 250
    bus.write(1, "Return_Delay_Time", 0)
    assert bus.read(1, "Return_Delay_Time") == 0 == sim.chain.motor(1).get("Return_Delay_Time")
    bus.write(3, "Homing_Offset", -1234)  # signed 4-byte round trip
    assert bus.read(3, "Homing_Offset") == -1234


def test_sync_read_write_and_dynamics(sim, bus):
    ids = list(range(1, 7))
    for i in ids:
        sim.chain.motor(i).set_present(1000 + 100 * i)
    assert bus.sync_read_values("Present_Position") == {i: 1000 + 100 * i for i in ids}
    bus.sync_write("Goal_Position", {i: 1000 + 100 * i for i in ids})
    bus.write_all("Torque_Enable", {i: 1 for i in ids})
    bus.sync_write("Goal_Position", {i: 2000 + 10 * i for i in ids})
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        pos = bus.sync_read_values("Present_Position")
        if all(abs(pos[i] - (2000 + 10 * i)) <= 1 for i in ids):
            break
        time.sleep(0.02)
    assert all(abs(pos[i] - (2000 + 10 * i)) <= 1 for i in ids), pos
    # a SYNC READ skips absent ids: id 9 times out, the rest answer (partial result)
    res = bus.sync_read("Present_Position", [1, 2], retries=0)
    assert res.ok and set(res.values) == {1, 2}


def test_bulk_read_and_write_mix_registers_per_motor(sim, bus):
    for i in range(1, 7):
        sim.chain.motor(i).set_present(1500 + i)
    sim.chain.motor(2).count = 0.0  # a negative Homing_Offset read back signed, next to unsigned positions
    bus.write(2, "Homing_Offset", -77)
    names = {1: "Present_Position", 2: "Homing_Offset", 3: "Return_Delay_Time", 6: "Present_Position"}
    n = sim.chain.requests
    assert bus.bulk_read_values(names) == {1: 1501, 2: -77, 3: 250, 6: 1506}
    assert sim.chain.requests == n + 1 and sim.chain.log[-1] == P.BULK_READ  # one transaction for all four
    # BULK WRITE: a different register (and size) per motor, in one packet, no reply
    bus.bulk_write({1: ("LED", 1), 3: ("Return_Delay_Time", 9), 5: ("Homing_Offset", -5)})
    assert [bus.read(1, "LED"), bus.read(3, "Return_Delay_Time"), bus.read(5, "Homing_Offset")] == [1, 9, -5]
    assert sim.chain.log[-4:] == [P.BULK_WRITE, P.READ, P.READ, P.READ]
    with pytest.raises(ValueError, match="read-only"):
        bus.bulk_write({1: ("LED", 0), 2: ("Present_Position", 0)})
    assert bus.read(1, "LED") == 1  # nothing of a refused BULK WRITE went out
    with pytest.raises(KeyError, match="not on this bus"):
        bus.bulk_read({9: "Present_Position"})
    # faults as SYNC READ: a dropped reply is a per-id timeout, a retry asks only that id again
    sim.chain.inject("drop", 1, ids=[3])
    res = bus.bulk_read(names, retries=0)
    assert set(res.values) == {1, 2, 6} and isinstance(res.errors[3], P.BusTimeout)
    sim.chain.inject("drop", 1, ids=[6])
    n = sim.chain.requests
    assert bus.bulk_read_values(names, retries=1)[6] == 1506 and sim.chain.requests == n + 2
    sim.chain.inject("bad_crc", 1, ids=[1])
    with pytest.raises(P.CorruptReply):
        bus.bulk_read_values(names, retries=0)


def test_stuffed_position_read_over_pty(sim, bus):
    sim.chain.motor(2).set_present(0x00FDFFFF)
    assert bus.read(2, "Present_Position") == 0x00FDFFFF
    assert bus.sync_read_values("Present_Position", [1, 2, 3])[2] == 0x00FDFFFF


def test_per_model_tables_and_firmware_rules(sim, bus):
    assert "Present_Load" in MODELS["xl430-w250"].registers and "Current_Limit" not in MODELS["xl430-w250"].registers
    assert MODELS["xl330-m288"].registers["Present_Current"].addr == 126
    with pytest.raises(KeyError, match="no current registers"):
        bus.read(1, "Present_Current")
    with pytest.raises(P.ProtocolError) as e:  # XL430 has no Current_Limit: Access Error on the wire
        bus.write_raw(1, 38, P.int_to_bytes(500, 2))
    assert e.value.code == 7 and e.value.motor_id == 1
    bus.write(3, "Current_Limit", 500)  # the XL330 has it
    bus.write(3, "Torque_Enable", 1)
    with pytest.raises(P.ProtocolError) as e:  # EEPROM write with torque on
        bus.write(3, "Operating_Mode", 4)
    assert e.value.code == 7
    bus.write(3, "Torque_Enable", 0)
    with pytest.raises(P.ProtocolError) as e:  # XL430 does not support mode 5
        bus.write(1, "Operating_Mode", 5)
    assert e.value.code == 4
    with pytest.raises(ValueError, match="read-only"):
        bus.write(1, "Present_Position", 0)
    # a mode change resets the gains: write gains after the mode
    bus.write(3, "Position_P_Gain", 1500)
    bus.write(3, "Operating_Mode", 4)
    assert bus.read(3, "Position_P_Gain") == 400
    # homing offset and drive mode: Present = s * actual + offset
    m = sim.chain.motor(4)
    m.count = 1000.0
    bus.write(4, "Homing_Offset", 47)
    assert bus.read(4, "Present_Position") == 1047
    bus.write(4, "Drive_Mode", 1)
    assert bus.read(4, "Present_Position") == -1000 + 47


def test_broadcast_silence_and_status_return_level(sim, bus):
    n = sim.chain.requests
    with bus.lock:
        got = bus._transact(P.write_packet(P.BROADCAST_ID, 65, b"\x01"), [P.BROADCAST_ID], "bcast")
    assert got == {} and sim.chain.requests == n + 1
    assert all(m.get("LED") == 1 for m in sim.chain.motors.values())  # executed, silently
    bus.write(5, "Status_Return_Level", 1)  # READ replies only
    with bus.lock:
        assert bus._transact(P.write_packet(5, 65, b"\x00"), [5], "w") == {}
    assert sim.chain.motor(5).get("LED") == 0
    assert bus.read(5, "LED") == 0


def test_dropped_reply_is_timeout_with_ids_and_retry_recovers(sim, bus):
    sim.chain.inject("drop", 2, ids=[3, 5])
    res = bus.sync_read("Present_Position", retries=0)
    assert set(res.values) == {1, 2, 4, 6} and set(res.errors) == {3, 5}
    assert all(isinstance(e, P.BusTimeout) for e in res.errors.values())
    sim.chain.inject("drop", 2, ids=[3, 5])
    with pytest.raises(P.BusTimeout) as e:
        bus.sync_read_values("Present_Position", retries=0)
    assert e.value.ids_missing == (3, 5)
    sim.chain.inject("drop", 1, ids=[4])
    assert len(bus.sync_read_values("Present_Position", retries=1)) == 6  # retry asks id 4 again
    sim.chain.inject("drop", 1)
    with pytest.raises(P.BusTimeout) as e:
        bus.ping(2, retries=0)
    assert e.value.ids_missing == (2,)
    assert bus.stats.timeouts >= 3


def test_bad_crc_is_corrupt_reply(sim, bus):
    sim.chain.inject("bad_crc", 1, ids=[2])
    with pytest.raises(P.CorruptReply) as e:
        bus.read(2, "Present_Position", retries=0)
    assert e.value.ids == (2,)
    sim.chain.inject("bad_crc", 1, ids=[6])
    res = bus.sync_read("Present_Position", retries=0)
    assert set(res.errors) == {6} and isinstance(res.errors[6], P.CorruptReply)
    sim.chain.inject("bad_crc", 1)
    assert bus.read(2, "ID", retries=1) == 2


def test_garbage_echo_and_split_replies_are_tolerated(sim, bus):
    for kind in ("garbage", "echo", "split"):
        sim.chain.inject(kind, 6)
        assert bus.sync_read_values("Present_Position", retries=0) == {i: 2048 for i in range(1, 7)}, kind
        sim.chain.inject(kind, 1)
        assert bus.ping(3, retries=0) == (1200, 46), kind
    assert bus.stats.bad_packets == 0


def test_overload_alert_raises_hardware_error_and_drops_torque(sim, bus):
    bus.write_all("Torque_Enable", {i: 1 for i in range(1, 7)})
    sim.chain.overload(4)
    assert sim.chain.motor(4).get("Torque_Enable") == 0
    with pytest.raises(P.HardwareError) as e:
        bus.sync_read_values("Present_Position")
    assert e.value.motor_id == 4 and e.value.bits == 0x20 and e.value.names == ["Overload"]
    with pytest.raises(P.HardwareError):
        bus.write(4, "Torque_Enable", 1)
    assert sim.chain.motor(4).get("Torque_Enable") == 0  # cannot re-enable while latched
    bus.reboot(4)
    assert bus.read(4, "Hardware_Error_Status") == 0 and bus.read(4, "Torque_Enable") == 0
    bus.write(4, "Torque_Enable", 1)
    assert bus.read(4, "Torque_Enable") == 1


def test_loopback_transport_and_config_validation():
    chain = SimChain({1: "xl330-m077"})
    bus = DynamixelBus(BusConfig(port="loop"), {1: "xl330-m077"}, transport=LoopbackTransport(chain))
    assert bus.ping(1) == (1190, 46)
    with pytest.raises(ValueError, match="baudrate"):
        BusConfig(baudrate=12345)
    with pytest.raises(ValueError, match="unknown model"):
        DynamixelBus(BusConfig(port="x"), {1: "xm540"}, transport=LoopbackTransport(chain))
    with pytest.raises(P.DynamixelError, match="cannot open serial port"):
        DynamixelBus(BusConfig(port="/nonexistent/ttyACM9"), {1: "xl330-m077"})


def test_simulator_cli_serves_another_process():
    import subprocess
    import sys
    proc = subprocess.Popen([sys.executable, "-m", "rewind_jax.envs.koch.simulator", "--arms", "leader", "follower"],
                            stdout=subprocess.PIPE, text=True)
    try:
        lines = [proc.stdout.readline().strip() for _ in range(2)]
        assert [ln.split(":")[0] for ln in lines] == ["leader0", "follower1"]
        port = lines[1].split(": ")[1]
        with DynamixelBus(BusConfig(port=port, timeout_s=0.2), FOLLOWER_MODELS) as b:
            assert [b.ping(i, retries=2)[0] for i in (1, 6)] == [1060, 1200]
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_bus_watchdog_trip_stops_motor_and_refuses_goals(sim, bus):
    bus.write(2, "Torque_Enable", 1)
    bus.write(2, "Bus_Watchdog", 5)  # 100 ms
    time.sleep(0.3)  # silence on the bus
    assert bus.read(2, "Bus_Watchdog") == -1
    with pytest.raises(P.ProtocolError) as e:
        bus.write(2, "Goal_Position", 3000)
    assert e.value.code == 4
    bus.write(2, "Bus_Watchdog", 0)
    bus.write(2, "Goal_Position", 3000)
    assert sim.chain.motor(2).target == 3000.0
