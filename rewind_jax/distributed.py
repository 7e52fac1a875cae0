"""Multi-host start-up through JAX's own distributed runtime (``jax.distributed.initialize``).

A multi-host run is N copies of the same program, one per host (or per GPU), that each call
``maybe_initialize()`` before any other JAX call. Afterwards ``jax.devices()`` lists every process's
devices, so ``parallel.make_mesh()`` builds one 'data' mesh over all of them and the jitted steps run as
one SPMD program across hosts. See docs/multihost.md.

Environment variables read (all three or none; unset = single host, nothing is called):

    JAX_COORDINATOR_ADDRESS  host:port of process 0's coordinator service, the same on every process
                             (JAX itself also reads this name in ``jax.distributed.initialize``)
    JAX_NUM_PROCESSES        number of processes in the job            (-> ``num_processes``)
    JAX_PROCESS_ID           this process's id, 0 .. N-1, dense         (-> ``process_id``)

Optional, read by JAX itself inside ``initialize``: ``JAX_LOCAL_DEVICE_IDS`` (comma-separated local GPU
ids this process uses, e.g. one process per GPU) and ``JAX_COORDINATOR_BIND_ADDRESS``. We also pass
``JAX_DISTRIBUTED_TIMEOUT`` (seconds, default 300) as ``initialization_timeout``.

On Slurm / Open MPI / TPU pods JAX can find all of this itself: set ``JAX_CLUSTER_DETECTION`` to
``slurm``, ``ompi``, ``mpi4py`` or ``auto`` (any that JAX detects) to call ``initialize`` with that
``cluster_detection_method`` (``auto`` passes None) instead of the three variables.
"""

from __future__ import annotations

import os
from typing import Mapping

ADDRESS = "JAX_COORDINATOR_ADDRESS"
NUM_PROCESSES = "JAX_NUM_PROCESSES"
PROCESS_ID = "JAX_PROCESS_ID"
TIMEOUT = "JAX_DISTRIBUTED_TIMEOUT"
CLUSTER_DETECTION = "JAX_CLUSTER_DETECTION"


def distributed_args(env: Mapping[str, str] | None = None) -> dict | None:
    """The ``jax.distributed.initialize`` keyword arguments the environment asks for, or None.

    Raises ValueError naming the variable when only some of the three are set or a value is malformed.
    """
    env = os.environ if env is None else env
    timeout = _int(env, TIMEOUT, 300, minimum=1)
    method = env.get(CLUSTER_DETECTION, "").strip()
    names = (ADDRESS, NUM_PROCESSES, PROCESS_ID)
    present = [n for n in names if env.get(n, "").strip()]
    if method:
        if method not in ("auto", "slurm", "ompi", "mpi4py"):
            raise ValueError(f"{CLUSTER_DETECTION}={method!r}: expected one of auto, slurm, ompi, mpi4py")
        args = {"cluster_detection_method": None if method == "auto" else method,
                "initialization_timeout": timeout}
        # explicit values still win over detected ones (JAX only detects the unset arguments)
        if env.get(ADDRESS, "").strip():
            args["coordinator_address"] = env[ADDRESS].strip()
        if env.get(NUM_PROCESSES, "").strip():
            args["num_processes"] = _int(env, NUM_PROCESSES, None, minimum=1)
        if env.get(PROCESS_ID, "").strip():
            args["process_id"] = _int(env, PROCESS_ID, None, minimum=0)
        return args
    if not present:
        return None
    if len(present) != len(names):
        missing = [n for n in names if n not in present]
        raise ValueError(f"multi-host start-up: found {', '.join(present)} but not {', '.join(missing)}; "
                         f"set all of {', '.join(names)} (or none for a single-host run)")
    address = env[ADDRESS].strip()
    if ":" not in address or not address.rsplit(":", 1)[1].isdigit():
        raise ValueError(f"{ADDRESS}={address!r}: expected host:port of process 0, e.g. 10.0.0.1:1234")
    num = _int(env, NUM_PROCESSES, None, minimum=1)
    pid = _int(env, PROCESS_ID, None, minimum=0)
    if pid >= num:
        raise ValueError(f"{PROCESS_ID}={pid}: expected 0 .. {NUM_PROCESSES}-1 = {num - 1}")
    return {"coordinator_address": address, "num_processes": num, "process_id": pid,
            "initialization_timeout": timeout}


def maybe_initialize(env: Mapping[str, str] | None = None) -> bool:
    """Call ``jax.distributed.initialize`` when the environment asks for a multi-host run.

    Must run before any other JAX computation (JAX refuses afterwards). Returns True when the
    distributed runtime is (now) initialised, False for a single-host run, where nothing is touched.
    """
    args = distributed_args(env)
    if args is None:
        return False
    import jax
    if jax.distributed.is_initialized():
        return True
    jax.distributed.initialize(**args)
    return True


def describe() -> dict:
    """Process/device counts of this run (for logs and benchmark JSON)."""
    import jax
    return {"process_index": jax.process_index(), "process_count": jax.process_count(),
            "local_device_count": jax.local_device_count(), "device_count": jax.device_count()}


def _int(env: Mapping[str, str], name: str, default: int | None, minimum: int) -> int:
    raw = env.get(name, "").strip()
    if not raw:
        if default is None:
            raise ValueError(f"{name}: not set")
        return default
    try:
        value = int(raw)
    except ValueError:
        raise ValueError(f"{name}={raw!r}: expected an integer") from None
    if value < minimum:
        raise ValueError(f"{name}={value}: expected >= {minimum}")
    return value
