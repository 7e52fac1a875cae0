"""Write MetaWorld instruction sets with a local LLM (the paper's augmentation), same JSON as shipped.

    python -m rewind_jax.data.instructions.generate --model /path/to/Mistral-7B-Instruct-v0.3 \\
        --out my_instructions.json [--seed 0] [--max-tries 5]

Canonical instructions are taken from the shipped ``metaworld.json``; the model writes 4 paraphrases per
train task and 3 held-out paraphrases per eval task through a ``transformers`` text-generation pipeline
on a local path (nothing is downloaded: ``local_files_only``). The result passes
``rewind_jax.data.metaworld.validate_instructions`` before it is written; load it with
``load_instructions(path)``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
from typing import Callable, Sequence

from rewind_jax.envs.metaworld import EVAL_TASKS, TRAIN_TASKS

PROMPT = ("Rewrite the following robot instruction in {n} different ways. Keep the meaning, vary the wording, "
          "one short imperative sentence per line, no numbering, nothing else.\nInstruction: {text}\n")


def parse_paraphrases(text: str, canonical: str) -> list[str]:
    """Lines of model output -> cleaned, de-duplicated sentences (numbering and quotes stripped)."""
    out, seen = [], {canonical.strip().lower()}
    for line in text.splitlines():
        s = re.sub(r"^\s*(?:[-*\u2022]|\d+[.)])\s*", "", line).strip().strip('"').strip()
        if len(s) < 4 or s.lower().startswith(("instruction", "rewrite", "here are")):
            continue
        if not s.endswith((".", "!")):
            s += "."
        if s.lower() not in seen:
            seen.add(s.lower())
            out.append(s)
    return out


def paraphrase_all(generate_text: Callable[[str], str], canonical: dict[str, str], max_tries: int = 5) -> dict:
    """Build the instruction dict; ``generate_text(prompt) -> completion``. Raises if a task gets too few."""
    tasks = {}
    for task, text in canonical.items():
        n, field = (4, "train") if task in TRAIN_TASKS else (3, "heldout")
        got: list[str] = []
        for _ in range(max_tries):
            for s in parse_paraphrases(generate_text(PROMPT.format(n=n, text=text)), text):
                if s.lower() not in {g.lower() for g in got}:
                    got.append(s)
            if len(got) >= n:
                break
        if len(got) < n:
            raise RuntimeError(f"{task}: the model gave {len(got)} usable paraphrases of {text!r}, expected {n}")
        tasks[task] = {"canonical": text, field: got[:n]}
    return {"format": "rewind-instructions", "version": 1, "source": "local LLM paraphrases", "tasks": tasks}


def pipeline_generator(model_path: str, seed: int = 0, max_new_tokens: int = 160) -> Callable[[str], str]:
    """A prompt -> completion function over a local ``transformers`` causal LM (sampling, seeded)."""
    if not os.path.isdir(model_path):
        raise FileNotFoundError(f"--model {model_path}: not a local model directory")
    import transformers

    transformers.set_seed(seed)
    pipe = transformers.pipeline("text-generation", model=model_path, tokenizer=model_path,
                                 model_kwargs={"local_files_only": True})

    def generate_text(prompt: str) -> str:
        out = pipe(prompt, max_new_tokens=max_new_tokens, do_sample=True, temperature=0.8,
                   return_full_text=False)
        return out[0]["generated_text"]

    return generate_text


def main(argv: Sequence[str] | None = None) -> None:
    from rewind_jax.data.metaworld import load_instructions, validate_instructions

    ap = argparse.ArgumentParser(prog="python -m rewind_jax.data.instructions.generate", description=__doc__)
    ap.add_argument("--model", required=True, help="local directory of a transformers causal LM")
    ap.add_argument("--out", required=True, help="output JSON path")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-tries", type=int, default=5)
    a = ap.parse_args(argv)
    canonical = {t: e["canonical"] for t, e in load_instructions()["tasks"].items()}
    data = paraphrase_all(pipeline_generator(a.model, a.seed), canonical, a.max_tries)
    validate_instructions(data, a.out)
    with open(a.out, "w") as f:
        json.dump(data, f, indent=1)
    print(f"wrote {a.out}: {len(data['tasks'])} tasks")


if __name__ == "__main__":
    main()
