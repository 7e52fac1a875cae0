"""Koch bus control-loop throughput against the pty simulator.

Per tick and per bus: SYNC READ Present_Position (6 motors) + SYNC WRITE Goal_Position. Reports ticks/s
for one bus and for four buses (the bimanual rig) serviced sequentially and with a thread per bus (as
ArmGroup does), both without and with the wire time emulated (``--byte-time-us``, 10 at 1 Mbps), the codec
time per tick (encode + framing/CRC/decode, measured inside the bus), and a pure in-process codec
micro-benchmark.

    python bench/koch_bus.py [--out bench/out/koch_bus.json] [--quick] [--byte-time-us 10]
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import platform
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from rewind_jax.envs.koch import protocol as P  # noqa: E402
from rewind_jax.envs.koch.bus import BusConfig, DynamixelBus  # noqa: E402
from rewind_jax.envs.koch.simulator import FOLLOWER_MODELS, SimRig  # noqa: E402


def loop(n_buses: int, ticks: int, threads: bool = False, byte_time_s: float = 0.0) -> dict:
    with SimRig(["follower"] * n_buses, byte_time_s=byte_time_s) as rig, \
            concurrent.futures.ThreadPoolExecutor(n_buses) as pool:
        buses = [DynamixelBus(BusConfig(port=p, timeout_s=0.05), FOLLOWER_MODELS) for p in rig.ports]
        for b in buses:  # warm-up
            b.sync_read_values("Present_Position")
        for b in buses:
            b.stats.codec_s = 0.0
        lat = []
        t0 = time.perf_counter()
        for _ in range(ticks):
            c = time.perf_counter()
            if threads:
                for f in [pool.submit(_tick, b) for b in buses]:
                    f.result()
            else:
                for b in buses:
                    _tick(b)
            lat.append(time.perf_counter() - c)
        dt = time.perf_counter() - t0
        codec = sum(b.stats.codec_s for b in buses)
        timeouts = sum(b.stats.timeouts for b in buses)
        for b in buses:
            b.close()
    lat.sort()
    return {"buses": n_buses, "threads": threads, "byte_time_us": 1e6 * byte_time_s, "ticks": ticks,
            "ticks_per_s": ticks / dt, "mean_tick_ms": 1e3 * dt / ticks,
            "p95_tick_ms": 1e3 * lat[int(0.95 * (len(lat) - 1))], "codec_us_per_tick": 1e6 * codec / ticks,
            "timeouts": timeouts}


def _tick(b: DynamixelBus) -> None:
    pos = b.sync_read_values("Present_Position", retries=2)
    b.sync_write("Goal_Position", pos)


def codec_micro(reps: int) -> dict:
    ids = list(range(1, 7))
    replies = b"".join(P.encode_status(i, 0, P.int_to_bytes(2048 + i, 4)) for i in ids)
    t0 = time.perf_counter()
    for _ in range(reps):
        P.sync_read_packet(132, 4, ids)
        P.sync_write_packet(116, 4, {i: P.int_to_bytes(2000 + i, 4) for i in ids})
        assert len(P.Framer().feed(replies)) == 6
    dt = time.perf_counter() - t0
    return {"reps": reps, "encode_decode_us_per_tick": 1e6 * dt / reps}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="bench/out/koch_bus.json")
    ap.add_argument("--quick", action="store_true", help="short run")
    ap.add_argument("--byte-time-us", type=float, default=10.0, help="emulated wire time per reply byte in the "
                    "second set of runs (10 = 1 Mbps)")
    a = ap.parse_args()
    wire = a.byte_time_us * 1e-6
    ticks = 100 if a.quick else 2000
    res = {
        "bench": "koch_bus",
        "machine": {"platform": platform.platform(), "python": platform.python_version(), "cpu_count": os.cpu_count(),
                    "processor": platform.processor()},
        "transport": "pty simulator thread per bus in the same process; wire_* runs sleep byte_time_us per reply "
                     "byte (no emulation of the request bytes or of USB latency), the others have none",
        "one_bus": loop(1, ticks),
        "four_buses_sequential": loop(4, ticks // 2),
        "four_buses_threads": loop(4, ticks // 2, threads=True),
        "wire_one_bus": loop(1, ticks, byte_time_s=wire),
        "wire_four_buses_sequential": loop(4, ticks // 2, byte_time_s=wire),
        "wire_four_buses_threads": loop(4, ticks // 2, threads=True, byte_time_s=wire),
        "codec": codec_micro(ticks * 5),
    }
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    with open(a.out, "w") as f:
        json.dump(res, f, indent=2)
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
