"""The house's arrows point one way: no module imports from a higher floor (docs/architecture.md).

Floors, lowest first (a module may import its own floor and any lower one):

    ground    rewind_jax, files, checkpoint, logging, parallel, distributed, pallas_triton
    world     envs/, koch/ (simulators and robots: they make raw episodes)
    data      data/ (episode and trajectory files, demo generation, dataset readers)
    encoders  encoders/ (frozen frame / text encoders, the encode step)
    reward    reward/ (the reward model, its sampler, training, metrics, handle, labelling)
    rl        rl/ (networks, IQL, SAC, replay, chunks, the offline and online loops)
    eval      eval/ (reward reports, policy evaluation, learning curves, figures)
    recipes   recipes/ (the MetaWorld and Koch recipes, the Recipe / Preset types), serve/ (the HTTP reward
              server), annotate/ (LeRobot datasets), export (whole tools); pipeline (the command
              `python -m rewind_jax.pipeline` and the old import path of recipes/metaworld/pipeline), fig5 and
              koch_pipeline (deprecated old paths of recipes/metaworld/fig5 and recipes/koch)

The CLI (train.py, eval.py, configs.py at the repository root) sits on top: nothing in rewind_jax imports it.
Every import counts, at a file's head or inside a function. ALLOWED lists the arrows that still run up,
each with its reason; an entry that no longer matches an import fails the test, so the list only shrinks.
"""

from __future__ import annotations

import ast
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGE = os.path.join(ROOT, "rewind_jax")

FLOORS = ("ground", "world", "data", "encoders", "reward", "rl", "eval", "recipes")
ROOMS = {"envs": "world", "koch": "world", "data": "data", "encoders": "encoders", "reward": "reward",
         "rl": "rl", "eval": "eval", "recipes": "recipes", "serve": "recipes", "annotate": "recipes"}
TOP_MODULES = {"files": "ground", "checkpoint": "ground", "logging": "ground", "parallel": "ground", "distributed": "ground",
               "pallas_triton": "ground", "pipeline": "recipes", "koch_pipeline": "recipes", "export": "recipes",
               "fig5": "recipes"}
CLI_MODULES = ("configs", "train", "eval")

ALLOWED = {
    ("rewind_jax.reward.labeling", "rewind_jax.rl.labels"):
        "deprecated forwards: LabelConfig / label_store / the transitions file under their old import path (lazy)",
    ("rewind_jax.koch.bridge.record", "rewind_jax.data.episodes"):
        "the demo recorder writes the raw-episode file format; not yet re-housed",
    ("rewind_jax.reward.handle", "rewind_jax.export"):
        "RewardModel.save_pretrained, a convenience forward to the model-folder writer (lazy)",
    ("rewind_jax.data.clips", "rewind_jax.reward.sampler"):
        "deprecated shim: the sampler's old import path (warns on import)",
    ("rewind_jax.data.clips", "rewind_jax.reward.model"):
        "deprecated shim: clip_indices / last_real_position under their old import path",
    ("rewind_jax.data.release", "rewind_jax.reward.release_weights"):
        "deprecated forwards of the moved .pth names and the old `pth` command (lazy, with a warning)",
}


HANDLE_TO_COME: dict[str, str] = {}
"""Modules outside reward/ that still load a reward run or call the model's reward functions themselves
instead of through rewind_jax.reward.handle.RewardModel."""
BY_HAND = {"rewind_jax.reward.trainer": {"load_reward_checkpoint"},
           "rewind_jax.reward.model": {"prefix_rewards", "final_rewards"}}
"""What a caller outside reward/ builds its reward function from when it does not use the handle."""


def module_name(path: str) -> str:
    rel = os.path.relpath(path, ROOT)[:-3].replace(os.sep, ".")
    return rel[: -len(".__init__")] if rel.endswith(".__init__") else rel


def package_modules() -> dict[str, str]:
    out = {}
    for d, _, files in os.walk(PACKAGE):
        for f in files:
            if f.endswith(".py"):
                out[module_name(os.path.join(d, f))] = os.path.join(d, f)
    return out


MODULES = package_modules()


def floor(module: str) -> str:
    parts = module.split(".")
    if len(parts) == 1:
        return "ground"
    if parts[1] in ROOMS:
        return ROOMS[parts[1]]
    if parts[1] in TOP_MODULES:
        return TOP_MODULES[parts[1]]
    raise AssertionError(f"{module}: no floor for this module; add it to ROOMS or TOP_MODULES of this test "
                         "and to docs/architecture.md")


def _owner(name: str) -> str | None:
    """The package module ``name`` (a module or a name inside one) resolves to."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def imports(module: str) -> list[tuple[str, int, bool]]:
    """(imported rewind_jax module, line, at the file's head) of every import in ``module``."""
    path = MODULES[module]
    tree = ast.parse(open(path).read(), path)
    package = module if path.endswith("__init__.py") else module.rpartition(".")[0]
    head = {id(n) for n in tree.body}
    for n in tree.body:  # imports under a module-level `if` / `try` (e.g. TYPE_CHECKING) still sit at the head
        if isinstance(n, (ast.If, ast.Try)):
            head |= {id(c) for c in ast.walk(n)}
    out = []
    for n in ast.walk(tree):
        names = []
        if isinstance(n, ast.Import):
            names = [a.name for a in n.names]
        elif isinstance(n, ast.ImportFrom):
            base = n.module or ""
            if n.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - n.level + 1] + ([base] if base else []))
            names = [f"{base}.{a.name}" for a in n.names]
        for name in names:
            if name.split(".")[0] == "rewind_jax":
                owner = _owner(name)
                if owner and owner != module:
                    out.append((owner, n.lineno, id(n) in head))
            if name.split(".")[0] in CLI_MODULES and not name.startswith("rewind_jax"):
                out.append((name.split(".")[0], n.lineno, id(n) in head))
    return out


def all_arrows() -> list[tuple[str, str, int]]:
    return [(m, dep, line) for m in sorted(MODULES) for dep, line, _ in imports(m)]


def test_every_module_has_a_floor():
    for m in MODULES:
        floor(m)


def test_nothing_in_the_package_imports_the_cli():
    bad = [f"{m}:{line} imports {dep}" for m, dep, line in all_arrows() if dep in CLI_MODULES]
    assert not bad, bad


def test_no_arrow_runs_up():
    up = {}
    for m, dep, line in all_arrows():
        if dep in CLI_MODULES:
            continue
        if FLOORS.index(floor(dep)) > FLOORS.index(floor(m)):
            up.setdefault((m, dep), []).append(line)
    unexplained = [f"{m} ({floor(m)}) imports {dep} ({floor(dep)}) at line(s) {lines}"
                   for (m, dep), lines in sorted(up.items()) if (m, dep) not in ALLOWED]
    assert not unexplained, "imports from a higher floor:\n" + "\n".join(unexplained)
    stale = [f"{m} -> {dep}" for (m, dep) in ALLOWED if (m, dep) not in up]
    assert not stale, f"ALLOWED lists arrows that no longer exist (remove them): {stale}"


def test_no_circular_imports_at_file_heads():
    """Head imports only (a lazy import inside a function cannot make an import cycle)."""
    graph = {m: sorted({dep for dep, _, at_head in imports(m) if at_head and dep in MODULES}) for m in MODULES}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for d in graph[m]:
            if state.get(d) == 1:
                pytest.fail("import cycle: " + " -> ".join(stack[stack.index(d):] + [d]))
            if d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def test_callers_outside_the_reward_stage_use_the_handle():
    """RewardModel.load + rm.device_prefix_rewards / device_final_rewards / label_episode, not
    load_reward_checkpoint + a hand-built lambda over prefix_rewards (checked in the package and the CLI)."""
    files = {m: p for m, p in MODULES.items() if floor(m) != "reward"}
    files.update({name: os.path.join(ROOT, f"{name}.py") for name in CLI_MODULES})
    found = {}
    for m, path in sorted(files.items()):
        for n in ast.walk(ast.parse(open(path).read(), path)):
            if isinstance(n, ast.ImportFrom) and n.module in BY_HAND:
                names = sorted(BY_HAND[n.module] & {a.name for a in n.names})
                if names:
                    found.setdefault(m, []).append(f"line {n.lineno}: {names} from {n.module}")
    unexplained = {m: v for m, v in found.items() if m not in HANDLE_TO_COME}
    assert not unexplained, f"load the reward model through rewind_jax.reward.handle.RewardModel: {unexplained}"
    stale = sorted(set(HANDLE_TO_COME) - set(found))
    assert not stale, f"HANDLE_TO_COME lists modules that use the handle now (remove them): {stale}"
