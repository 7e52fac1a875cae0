"""A synthetic TrajectoryStore that needs nothing on disk: for CPU smoke runs and learning tests.

Each task has a random start and goal embedding; frame t of a trajectory of length T is the
interpolation start + (t / (T-1)) * (goal - start) plus noise, so progress is readable from the frame
and the instruction tells which task's goal counts. Instructions are a task vector plus paraphrase
noise; held-out paraphrases use fresh noise. Proprio is the frame's first 4 dims and the action the
(tanh-squashed) direction to the next frame's, so the offline phase has something to imitate.
Honest name in metadata: frame_encoder="synthetic".
"""

from __future__ import annotations

import numpy as np

from rewind_jax.data.store import TrajectoryStore


def synthetic_store(seed: int = 0, num_tasks: int = 6, demos_per_task: int = 5, min_length: int = 12,
                    max_length: int = 40, frame_dim: int = 32, text_dim: int = 16,
                    instructions_per_task: int = 3, heldout_per_task: int = 2, noise: float = 0.05,
                    task_prefix: str = "task", demo_seed: int | None = None) -> TrajectoryStore:
    """A store of num_tasks x demos_per_task trajectories with (T, frame_dim) frames, lengths in
    [min_length, max_length], and (instructions_per_task, text_dim) instruction embeddings per task.

    ``seed`` fixes the tasks (start/goal/instruction vectors); ``demo_seed`` the demos, so two stores
    with one seed and two demo seeds hold different demos of the same tasks (train / held-out split).
    """
    rng = np.random.default_rng(seed)
    demo_rng = np.random.default_rng(seed + 1_000_003 if demo_seed is None else demo_seed)
    trajs, tasks, instr, ho, acts = [], [], {}, {}, []
    for j in range(num_tasks):
        name = f"{task_prefix}-{j}"
        start, goal = rng.normal(size=(2, frame_dim))
        for _ in range(demos_per_task):
            T = int(demo_rng.integers(min_length, max_length + 1))
            p = np.linspace(0.0, 1.0, T)[:, None]
            trajs.append(start + p * (goal - start) + noise * demo_rng.normal(size=(T, frame_dim)))
            tasks.append(name)
            # actions: the direction of the next frame's first dims (last row unused), in [-1, 1]
            a = np.tanh(3.0 * np.diff(trajs[-1][:, :4], axis=0, append=trajs[-1][-1:, :4]))
            acts.append(a)
        z = rng.normal(size=text_dim)
        instr[name] = z + 0.1 * rng.normal(size=(instructions_per_task, text_dim))
        ho[name] = z + 0.1 * rng.normal(size=(heldout_per_task, text_dim))
    texts = {n: [f"{n} instruction {i}" for i in range(len(v))] for n, v in instr.items()}
    ho_texts = {n: [f"{n} paraphrase {i}" for i in range(len(v))] for n, v in ho.items()}
    return TrajectoryStore.build(
        trajs, tasks, instr, texts, ho, ho_texts,
        proprio=[t[:, :4] for t in trajs], actions=acts,
        metadata={"frame_encoder": "synthetic", "text_encoder": "synthetic", "source": "synthetic",
                  "seed": seed, "demo_seed": demo_seed})
