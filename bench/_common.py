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


def write_result(result: dict, out: str) -> None:
    """Write the benchmark's JSON to ``out`` (folders created) and print it."""
    import json
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    with open(out, "w") as f:
        json.dump(result, f, indent=2)
    print(json.dumps(result, indent=2))
