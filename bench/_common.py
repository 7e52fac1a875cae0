"""What every benchmark records beside its numbers."""

from __future__ import annotations

import os
import platform

import jax


def device_info() -> dict:
    """The device the numbers were measured on (first JAX device, device count, host CPUs)."""
    d = jax.devices()[0]
    return {"platform": d.platform, "device_kind": d.device_kind, "num_devices": jax.device_count(),
            "cpu_count": os.cpu_count(), "jax": jax.__version__, "python": platform.python_version()}


# named XLA compiler-option sets a benchmark can time a variant with (passed per compile through
# jit(...).lower(...).compile(options), so they change only that computation, unlike process-wide XLA_FLAGS)
XLA_OPTIONS = {"notriton": {"xla_gpu_enable_triton_gemm": False},
               "cublaslt": {"xla_gpu_enable_cublaslt": True}}


def xla_options(names) -> dict | None:
    """The merged compiler options of the named sets (unknown names are ignored), or None if empty."""
    opts = {}
    for n in names:
        opts.update(XLA_OPTIONS.get(n, {}))
    return opts or None


def write_result(result: dict, out: str) -> None:
    """Write the benchmark's JSON to ``out`` (folders created) and print it."""
    import json
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    with open(out, "w") as f:
        json.dump(result, f, indent=2)
    print(json.dumps(result, indent=2))


def trace_call(fn, out_dir: str) -> str | None:
    """Run ``fn()`` (already compiled and warm) under the JAX profiler and return the perfetto trace path
    (``out_dir/.../perfetto_trace.json.gz``), or None when the profiler wrote none."""
    import glob
    with jax.profiler.trace(out_dir, create_perfetto_trace=True):
        jax.block_until_ready(fn())
    found = sorted(glob.glob(os.path.join(out_dir, "**", "perfetto_trace.json.gz"), recursive=True))
    return found[-1] if found else None


def kernel_summary(trace_path: str, top: int = 40, per: int = 1) -> dict:
    """Device-side time by kernel name from a perfetto trace: total busy time, the span from the first
    kernel's start to the last one's end (busy / span = how full the GPU stream was), the kernel count
    and the ``top`` kernels by time. ``per`` divides counts and times (e.g. steps in the traced call)."""
    import gzip
    import json
    with gzip.open(trace_path, "rt") as f:
        t = json.load(f)
    events = t["traceEvents"] if isinstance(t, dict) else t
    names = {e["pid"]: e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"}
    dev = {pid for pid, n in names.items() if "/device:" in n}
    ks = [e for e in events if e.get("ph") == "X" and e.get("pid") in dev and "dur" in e]
    if not ks:
        return {"error": f"no device events in {trace_path}", "processes": sorted(set(names.values()))}
    span = max(e["ts"] + e["dur"] for e in ks) - min(e["ts"] for e in ks)
    out = summarise_kernels([(e["name"], e["dur"]) for e in ks], top, per)
    return {**out, "span_us": span / per, "busy_fraction": out["busy_us"] * per / span if span else None}


def summarise_kernels(kernels, top: int = 40, per: int = 1) -> dict:
    """(name, duration in us) pairs -> kernel count, total busy time and the ``top`` names by time (count,
    us and share of the busy time each), all divided by ``per``."""
    import collections
    by = collections.defaultdict(lambda: [0, 0.0])
    for name, dur in kernels:
        by[name][0] += 1
        by[name][1] += dur
    busy = sum(d for _, d in by.values())
    rows = sorted(by.items(), key=lambda kv: -kv[1][1])
    return {"per": per, "kernels": sum(c for c, _ in by.values()) / per, "busy_us": busy / per,
            "top": [{"name": n[:160], "count": c / per, "us": d / per, "share": d / busy if busy else None}
                    for n, (c, d) in rows[:top]]}


def compiled_op_count(compiled) -> int:
    """Instructions of a compiled XLA module's entry computation that do work (fusions, dots, copies, custom
    calls; not parameters, tuples, constants or bitcasts): on a GPU roughly the kernels one call launches
    outside loops, a proxy for launch-bound work that needs no profiler."""
    text = compiled.as_text()
    entry = text[text.index("ENTRY"):].split("\n}\n")[0]
    skip = {"parameter", "get-tuple-element", "tuple", "constant", "bitcast"}
    count = 0
    for line in entry.splitlines()[1:]:
        if " = " not in line:
            continue
        rhs = line.split(" = ", 1)[1].split("(", 1)[0].split()
        if rhs and rhs[-1] not in skip:
            count += 1
    return count
