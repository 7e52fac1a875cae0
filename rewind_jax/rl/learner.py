"""Learning while acting (REFERENCE.md §8): a learner thread trains while the robot collects rollouts.

The learner runs update rounds (e.g. 75 gradient steps per 250-step rollout) in its own thread and
publishes the parameters after each round into a ``ParamSlot`` (versioned, lock-protected). The rollout
loop (``act_while_learning``) fetches the latest published parameters after each reset and never waits
for the learner: rollout i acts with whatever checkpoint was newest when it started, and hands its data
to the learner when it ends. Timing is logged per round (seconds, version published, rollouts consumed)
and per rollout (seconds, version used, learner version when it ended).

Version 0 is the initial (pre-trained) parameters; round r publishes version r.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp

log = logging.getLogger(__name__)


class ParamSlot:
    """The latest published parameters and their version, guarded by a lock (one writer, many readers)."""

    def __init__(self, params: Any, version: int = 0):
        self._cond = threading.Condition()
        self._params, self._version = params, int(version)

    def publish(self, params: Any) -> int:
        """Replace the parameters; returns the new version (previous + 1)."""
        with self._cond:
            self._params = params
            self._version += 1
            self._cond.notify_all()
            return self._version

    def latest(self) -> tuple[int, Any]:
        """(version, params) of the newest publication; never blocks on the learner beyond the lock."""
        with self._cond:
            return self._version, self._params

    @property
    def version(self) -> int:
        with self._cond:
            return self._version

    def wait_for_version(self, version: int, timeout: float) -> bool:
        """Block until ``version`` or a later one is published, at most ``timeout`` s; True if it was."""
        with self._cond:
            return self._cond.wait_for(lambda: self._version >= version, timeout=timeout)


@dataclasses.dataclass(frozen=True)
class RoundLog:
    round: int
    """1-based round index; equals the version it published."""
    version: int
    seconds: float
    """Wall time of the update round (including waiting for the device to finish)."""
    rollouts: int
    """Rollout results handed to this round (new data)."""


@dataclasses.dataclass(frozen=True)
class RolloutLog:
    index: int
    version: int
    """Parameter version the rollout acted with."""
    seconds: float
    learner_version_at_end: int
    """Newest published version when the rollout ended (> version: the learner progressed meanwhile)."""


class LearnerError(RuntimeError):
    """The learner thread's update round raised; the original exception is the ``__cause__``."""


class Learner:
    """Runs ``update_round(state, new_rollouts) -> (state, params)`` in a thread, publishing ``params``.

    rounds_per_rollout: rounds owed per submitted rollout (the learner idles when it owes none, so the
      update-to-data ratio is fixed, e.g. 1 round = 75 gradient steps per rollout); None = run rounds
      back to back regardless of data. Each round gets the rollouts submitted since the previous one.
    copy_params: publish a fresh copy of the params' arrays, so an update that donates its state can
      never delete buffers a rollout is still acting with.
    on_log: optional callback ``(kind, dict)`` with kind "round" (e.g. a MetricsLogger adaptor).
    Use as a context manager, or ``start()`` / ``stop()``.
    """

    def __init__(self, update_round: Callable[[Any, list], tuple[Any, Any]], state: Any, initial_params: Any,
                 rounds_per_rollout: Optional[int] = 1, copy_params: bool = True,
                 on_log: Optional[Callable[[str, dict], None]] = None):
        if rounds_per_rollout is not None and int(rounds_per_rollout) < 1:
            raise ValueError(f"rounds_per_rollout: found {rounds_per_rollout}, expected None or >= 1")
        self.update_round, self.state = update_round, state
        self.rounds_per_rollout = rounds_per_rollout
        self.copy_params, self.on_log = copy_params, on_log
        self.slot = ParamSlot(self._ready(initial_params))
        self.rounds: list[RoundLog] = []
        self.error: Optional[BaseException] = None
        self._cond = threading.Condition()
        self._inbox: list = []
        self._owed = 0
        self._stop = False
        self._drain = False
        self._thread = threading.Thread(target=self._run, name="rewind-learner", daemon=True)

    def _ready(self, params):
        if self.copy_params:
            params = jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True) if isinstance(x, jax.Array) else x, params)
        return jax.block_until_ready(params)

    # -- rollout side ---------------------------------------------------------------------------------
    def start(self) -> "Learner":
        self._thread.start()
        return self

    def submit(self, rollout_result: Any) -> None:
        """Hand a finished rollout's data to the learner (returns at once)."""
        with self._cond:
            self._inbox.append(rollout_result)
            if self.rounds_per_rollout is not None:
                self._owed += int(self.rounds_per_rollout)
            self._cond.notify_all()

    def raise_if_failed(self) -> None:
        if self.error is not None:
            raise LearnerError(f"learner thread failed in round {len(self.rounds) + 1}: {self.error!r}") from self.error

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def stop(self, timeout: float = 30.0, drain: bool = False) -> None:
        """Stop after the current round (``drain``: after every owed round) and join the thread.

        Raises TimeoutError if the thread has not ended within ``timeout`` s (a round still running),
        then LearnerError if the thread failed.
        """
        with self._cond:
            self._stop, self._drain = True, drain
            self._cond.notify_all()
        if self._thread.ident is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                raise TimeoutError(f"learner thread still running {timeout} s after stop() (an update round is stuck?)")
        self.raise_if_failed()

    def __enter__(self) -> "Learner":
        return self.start()

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            self.stop()
        except LearnerError:
            if exc_type is None:
                raise

    # -- learner thread -------------------------------------------------------------------------------
    def _next_batch(self) -> Optional[list]:
        """Wait for work; None = stop now."""
        with self._cond:
            def ready():
                if self._stop and not (self._drain and self._owed > 0):
                    return True
                return self.rounds_per_rollout is None or self._owed > 0
            self._cond.wait_for(ready)
            if self._stop and not (self._drain and self._owed > 0):
                return None
            new, self._inbox = self._inbox, []
            self._owed = max(self._owed - 1, 0)
            return new

    def _run(self) -> None:
        while True:
            new = self._next_batch()
            if new is None:
                return
            t0 = time.perf_counter()
            try:
                self.state, params = self.update_round(self.state, new)
                params = self._ready(params)
            except BaseException as e:  # surfaced to the rollout loop / stop()
                self.error = e
                log.error("learner round %d failed: %r", len(self.rounds) + 1, e)
                return
            seconds = time.perf_counter() - t0
            version = self.slot.publish(params)
            rec = RoundLog(round=len(self.rounds) + 1, version=version, seconds=seconds, rollouts=len(new))
            self.rounds.append(rec)
            log.info("learner round %d: %.3f s, %d new rollouts, published version %d",
                     rec.round, seconds, rec.rollouts, version)
            if self.on_log is not None:
                self.on_log("round", dataclasses.asdict(rec))


def act_while_learning(rollout: Callable[[Any, int, int], Any], learner: Learner, num_rollouts: int,
                       reset: Optional[Callable[[int], None]] = None,
                       on_log: Optional[Callable[[str, dict], None]] = None) -> list[RolloutLog]:
    """The rollout loop: for each i, ``reset(i)`` (the operator's reset), then act with the newest params.

    rollout(params, version, i) -> result, handed to ``learner.submit`` as soon as it returns. There is
    no wait on the learner anywhere: only the reset separates rollouts. Raises LearnerError as soon as
    the learner thread has failed. Returns one RolloutLog per rollout (also logged, and passed to
    ``on_log("rollout", dict)``).
    """
    logs = []
    for i in range(int(num_rollouts)):
        learner.raise_if_failed()
        if reset is not None:
            reset(i)
        version, params = learner.slot.latest()
        t0 = time.perf_counter()
        result = rollout(params, version, i)
        seconds = time.perf_counter() - t0
        learner.submit(result)
        rec = RolloutLog(index=i, version=version, seconds=seconds, learner_version_at_end=learner.slot.version)
        logs.append(rec)
        log.info("rollout %d: %.3f s with params version %d (learner at %d)", i, seconds, version,
                 rec.learner_version_at_end)
        if on_log is not None:
            on_log("rollout", dataclasses.asdict(rec))
    learner.raise_if_failed()
    return logs
