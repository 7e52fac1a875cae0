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
