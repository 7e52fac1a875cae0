"""MetaWorld env throughput: steps/s without render, with render (default vs fast, crop vs direct), and
with N VectorEnv workers. Writes JSON with the machine description beside every number.

    python bench/metaworld_env.py [--out bench/out/metaworld_env.json] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from rewind_jax.envs.metaworld import MetaWorldConfig, MetaWorldEnv
from rewind_jax.envs.vector import VectorEnv


def _single(cfg: MetaWorldConfig, steps: int, task: str = "door-open") -> float:
    with MetaWorldEnv(task, 0, cfg) as env:
        obs, _ = env.reset()
        t0 = time.perf_counter()
        for _ in range(steps):
            obs, _, te, tr, _ = env.step(env.scripted_action(obs))
            if te or tr:
                obs, _ = env.reset()
        return steps / (time.perf_counter() - t0)


def _vector(cfg: MetaWorldConfig, n: int, steps: int) -> float:
    with VectorEnv(["door-open"] * n, list(range(n)), cfg, num_workers=n) as venv:
        venv.reset()
        t0 = time.perf_counter()
        for _ in range(steps):
            _, _, te, tr, _ = venv.step(venv.scripted_actions())
            done = np.flatnonzero(te | tr)
            if done.size:
                venv.reset_at(done)
        return n * steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="bench/out/metaworld_env.json")
    ap.add_argument("--quick", action="store_true", help="short run")
    a = ap.parse_args()
    steps = 30 if a.quick else 300
    base = MetaWorldConfig(horizon=10_000)
    results = {}
    results["no_render"] = _single(MetaWorldConfig(render=False, horizon=10_000), steps * 10)
    for mode in ("crop", "direct"):
        for fast in (False, True):
            cfg = MetaWorldConfig(render_mode=mode, fast_render=fast, horizon=10_000)
            results[f"render_{mode}_{'fast' if fast else 'default'}"] = _single(cfg, steps)
    cpus = os.cpu_count() or 1
    workers = [1, 2] if a.quick else sorted({1, 2, 4, min(8, cpus), cpus})
    results["vector"] = {str(n): _vector(base, n, steps) for n in workers}
    with MetaWorldEnv("reach", 0, base) as env:
        settings = env.render_settings()
        try:  # which GL implementation EGL gave us (llvmpipe = software, else the GPU driver)
            from OpenGL import GL

            env._renderer._gl.make_current()
            settings["gl_renderer"] = GL.glGetString(GL.GL_RENDERER).decode()
        except Exception as e:  # noqa: BLE001
            settings["gl_renderer"] = f"unknown ({type(e).__name__})"
    import mujoco

    out = {"unit": "env steps/s (scripted policy, door-open)", "results": results, "steps": steps,
           "machine": {"platform": platform.platform(), "python": platform.python_version(), "cpu_count": cpus,
                       "gl_backend": settings.get("gl_backend"), "gl_renderer": settings.get("gl_renderer"), "MUJOCO_GL": os.environ.get("MUJOCO_GL"),
                       "mujoco": mujoco.__version__},
           "render_settings_default": settings, "quick": a.quick}
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    with open(a.out, "w") as f:
        json.dump(out, f, indent=1)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
