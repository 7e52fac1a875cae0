"""N MetaWorld envs stepped by worker processes, with batched reset/step over stacked arrays.

    venv = VectorEnv(["door-open", "reach"], seeds=[0, 1], config=MetaWorldConfig(), num_workers=2)
    obs, info = venv.reset()                     # obs["state"]: (N, 39), obs["image"]: (N, 224, 224, 3)
    obs, reward, terminated, truncated, info = venv.step(actions)          # actions: (N, 4)
    done = np.flatnonzero(terminated | truncated)
    if done.size:                                # NO implicit auto-reset: the caller restarts ended envs
        new_obs, _ = venv.reset_at(done)         # (len(done), ...) observations of the fresh episodes
        for k in obs: obs[k][done] = new_obs[k]

Env i lives in worker ``i % num_workers`` (each worker owns its envs and its own GL contexts).
Stepping while any env's episode has ended raises ValueError until it is reset, so a forgotten
reset is an error rather than silently wrong data. ``num_workers=0`` runs the envs in this process
(same results; handy for debugging). Every wait on a worker has a timeout and checks that the process
is alive, so a crashed or stuck worker raises ``VectorEnvError`` naming the worker and its envs and
the run does not hang; after such an error the VectorEnv is closed.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
import traceback
from typing import Any, Sequence

import numpy as np

from rewind_jax.envs.metaworld import ACTION_DIM, MetaWorldConfig, MetaWorldEnv


class VectorEnvError(RuntimeError):
    """A worker died, timed out or raised; the message names the worker, its envs and the cause."""


def _stack_obs(obs_list: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.stack([o[k] for o in obs_list]) for k in obs_list[0]}


def _stack_info(info_list: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    keys = set(info_list[0]).intersection(*info_list[1:]) if len(info_list) > 1 else set(info_list[0])
    return {k: np.asarray([i[k] for i in info_list]) for k in sorted(keys)}


class _EnvGroup:
    """The envs one worker owns, addressed by their global index."""

    def __init__(self, specs: list[tuple[int, str, int]], config: MetaWorldConfig):
        self.envs = {i: MetaWorldEnv(task, seed, config) for i, task, seed in specs}

    def handle(self, cmd: str, arg):
        if cmd == "reset":
            return [(i, *self.envs[i].reset()) for i in arg]
        if cmd == "step":
            return [(i, *self.envs[i].step(a)) for i, a in arg]
        if cmd == "scripted":
            return [(i, self.envs[i].scripted_action()) for i in arg]
        if cmd == "render_settings":
            return [(i, self.envs[i].render_settings()) for i in arg]
        if cmd == "debug":  # test hook: simulate a crash or a hang
            op, val = arg
            if op == "exit":
                os._exit(int(val))
            if op == "sleep":
                time.sleep(float(val))
            return []
        raise ValueError(f"unknown VectorEnv command {cmd!r}")

    def close(self):
        for e in self.envs.values():
            e.close()


def _worker(conn, specs, config):
    group = None
    try:
        group = _EnvGroup(specs, config)
        conn.send(("ok", None))
        while True:
            cmd, arg = conn.recv()
            if cmd == "close":
                break
            try:
                conn.send(("ok", group.handle(cmd, arg)))
            except Exception:  # noqa: BLE001 - report to the parent, keep serving
                conn.send(("error", traceback.format_exc()))
    except (EOFError, KeyboardInterrupt):
        pass
    except Exception:  # noqa: BLE001 - construction failed
        try:
            conn.send(("error", traceback.format_exc()))
        except Exception:  # noqa: BLE001
            pass
    finally:
        if group is not None:
            group.close()
        conn.close()


class VectorEnv:
    """N single-task MetaWorld envs (``tasks[i]``, ``seeds[i]``) over ``num_workers`` processes.

    Returns stacked arrays: obs dict of (N, ...) arrays, reward (N,) float32, terminated/truncated
    (N,) bool, info dict of (N,) arrays (the keys all envs share: "success", "t", the env's reward terms).
    """

    def __init__(self, tasks: Sequence[str], seeds: Sequence[int], config: MetaWorldConfig = MetaWorldConfig(),
                 num_workers: int | None = None, timeout_s: float = 300.0, start_method: str = "spawn"):
        tasks, seeds = list(tasks), [int(s) for s in seeds]
        if len(tasks) != len(seeds) or not tasks:
            raise ValueError(f"VectorEnv: expected equal, non-empty tasks and seeds lists, got {len(tasks)} tasks "
                             f"and {len(seeds)} seeds")
        config.validate()
        self.tasks, self.seeds, self.config = tasks, seeds, config
        self.num_envs = len(tasks)
        n_workers = min(self.num_envs, os.cpu_count() or 1) if num_workers is None else int(num_workers)
        if n_workers < 0:
            raise ValueError(f"VectorEnv num_workers: expected >= 0, got {num_workers}")
        self.num_workers = min(n_workers, self.num_envs)
        self.timeout_s = float(timeout_s)
        self._closed = False
        self._running = np.zeros(self.num_envs, bool)  # episode in progress (reset and not yet ended)
        self._local: _EnvGroup | None = None
        self._procs: list = []
        self._conns: list = []
        if self.num_workers == 0:
            self._local = _EnvGroup([(i, t, s) for i, (t, s) in enumerate(zip(tasks, seeds))], config)
            self._owner = [0] * self.num_envs
            return
        self._owner = [i % self.num_workers for i in range(self.num_envs)]
        ctx = mp.get_context(start_method)
        for w in range(self.num_workers):
            specs = [(i, tasks[i], seeds[i]) for i in range(self.num_envs) if self._owner[i] == w]
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_worker, args=(child, specs, config), daemon=True, name=f"metaworld-worker-{w}")
            p.start()
            child.close()
            self._procs.append(p)
            self._conns.append(parent)
        for w in range(self.num_workers):
            self._receive(w, "start")

    # -- public API -------------------------------------------------------------------------------
    def reset(self) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """Reset all envs -> (obs (N, ...), info)."""
        return self.reset_at(np.arange(self.num_envs))

    def reset_at(self, indices) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """Reset the envs at ``indices`` (e.g. the ended ones) -> (obs (len, ...), info) in that order."""
        idx = self._indices(indices)
        out = self._call("reset", {w: [i for i in idx if self._owner[i] == w] for w in self._workers_of(idx)})
        self._running[idx] = True
        return _stack_obs([out[i][0] for i in idx]), _stack_info([out[i][1] for i in idx])

    def step(self, actions) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """Step every env with ``actions`` (N, 4) -> (obs, reward, terminated, truncated, info), all (N, ...).

        Every env must be in a running episode (reset after it ended), otherwise this raises.
        """
        a = np.asarray(actions, np.float32)
        if a.shape != (self.num_envs, ACTION_DIM):
            raise ValueError(f"VectorEnv.step: expected actions of shape ({self.num_envs}, {ACTION_DIM}), got {a.shape}")
        return self.step_at(range(self.num_envs), a)

    def step_at(self, indices, actions) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray,
                                                 dict[str, np.ndarray]]:
        """Step only the envs ``indices`` (K,) with ``actions`` (K, 4); returns (K, ...) arrays in that order."""
        idx = [int(i) for i in indices]
        a = np.asarray(actions, np.float32)
        if a.shape != (len(idx), ACTION_DIM):
            raise ValueError(f"VectorEnv.step_at: expected actions of shape ({len(idx)}, {ACTION_DIM}), got {a.shape}")
        bad = [i for i in idx if not 0 <= i < self.num_envs]
        if bad:
            raise ValueError(f"VectorEnv.step_at: env indices {bad} outside [0, {self.num_envs})")
        ended = [i for i in idx if not self._running[i]]
        if ended:
            raise ValueError(f"VectorEnv.step: envs {ended} have no running episode (ended or never reset); "
                             "call reset_at(indices) for them first (there is no implicit auto-reset)")
        act = dict(zip(idx, a))
        out = self._call("step", {w: [(i, act[i]) for i in idx if self._owner[i] == w] for w in self._workers_of(idx)})
        obs = _stack_obs([out[i][0] for i in idx])
        reward = np.asarray([out[i][1] for i in idx], np.float32)
        terminated = np.asarray([out[i][2] for i in idx], bool)
        truncated = np.asarray([out[i][3] for i in idx], bool)
        self._running[idx] &= ~(terminated | truncated)
        return obs, reward, terminated, truncated, _stack_info([out[i][4] for i in idx])

    def scripted_actions(self) -> np.ndarray:
        """Each env's scripted-policy action at its current observation -> (N, 4) float32."""
        idx = list(range(self.num_envs))
        out = self._call("scripted", {w: [i for i in idx if self._owner[i] == w] for w in self._workers_of(idx)})
        return np.stack([out[i] for i in idx]).astype(np.float32)

    def render_settings(self) -> dict[str, Any]:
        """Env 0's render settings (all envs share the config), as recorded in dataset metadata."""
        return self._call("render_settings", {self._owner[0]: [0]})[0]

    def close(self) -> None:
        """Stop the workers (joins with a timeout, then terminates)."""
        if self._closed:
            return
        self._closed = True
        if self._local is not None:
            self._local.close()
        for c in self._conns:
            try:
                c.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for p in self._procs:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()
                p.join(timeout=5)
        for c in self._conns:
            c.close()

    def __enter__(self) -> "VectorEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    # -- plumbing ---------------------------------------------------------------------------------
    def _indices(self, indices) -> list[int]:
        idx = [int(i) for i in np.asarray(indices).reshape(-1)]
        bad = [i for i in idx if not 0 <= i < self.num_envs]
        if bad or len(set(idx)) != len(idx):
            raise ValueError(f"VectorEnv: indices must be unique and in [0, {self.num_envs}), got {idx}")
        if not idx:
            raise ValueError("VectorEnv: empty index list")
        return idx

    def _workers_of(self, idx: list[int]) -> list[int]:
        return sorted({self._owner[i] for i in idx})

    def _call(self, cmd: str, per_worker: dict[int, Any]) -> dict[int, Any]:
        if self._closed:
            raise VectorEnvError("VectorEnv used after close()")
        results: dict[int, Any] = {}
        if self._local is not None:
            for i, *rest in self._local.handle(cmd, per_worker.get(0, [])):
                results[i] = rest[0] if len(rest) == 1 else tuple(rest)
            return results
        for w, arg in per_worker.items():  # send to all first, so workers run in parallel
            try:
                self._conns[w].send((cmd, arg))
            except (BrokenPipeError, OSError) as e:
                self._fail(w, f"could not send {cmd!r} ({e})")
        for w in per_worker:
            for i, *rest in self._receive(w, cmd):
                results[i] = rest[0] if len(rest) == 1 else tuple(rest)
        return results

    def _receive(self, w: int, cmd: str):
        conn, proc = self._conns[w], self._procs[w]
        deadline = time.monotonic() + self.timeout_s
        while not conn.poll(0.05):
            if not proc.is_alive():
                if conn.poll(0):  # it may have written its last words before exiting
                    break
                self._fail(w, f"died with exit code {proc.exitcode} during {cmd!r}")
            if time.monotonic() > deadline:
                self._fail(w, f"no reply to {cmd!r} within timeout_s={self.timeout_s:g} s")
        try:
            status, payload = conn.recv()
        except (EOFError, OSError) as e:
            proc.join(timeout=2)  # reap it so the exit code is known
            self._fail(w, f"connection lost during {cmd!r} ({e}); exit code {proc.exitcode}")
        if status == "error":
            self._fail(w, f"raised during {cmd!r}:\n{payload}")
        return payload

    def _fail(self, w: int, what: str):
        envs = [f"{self.tasks[i]}/seed{self.seeds[i]}" for i in range(self.num_envs) if self._owner[i] == w]
        self.close()
        raise VectorEnvError(f"VectorEnv worker {w} (envs {envs}) {what}")
