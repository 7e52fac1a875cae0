"""Annotate a LeRobot dataset with a ReWiND progress reward, writing a new dataset in the same format.

    python -m rewind_jax.annotate --lerobot data/koch_pick --model models/rewind-koch \\
        --instruction "pick up the red cube" [--out data/koch_pick_rewind] [--camera top] [--success-bonus 125]

Every episode's frames (one camera, or ``observation.state`` for a model trained on the state encoder)
are encoded with the model's own frame encoder, and the reward of every prefix is computed in one
compiled call per episode. The output is a copy of the input (format v2.1 or v3.0, as the input) with
two float32 columns, each declared in ``meta/info.json`` (``{"dtype": "float32", "shape": [1],
"names": null}``) and with its statistics:

- ``observation.progress``: row t's progress R(o_0..o_t, z);
- ``next.reward``: the reward of row t's action, the progress after it, R(o_0..o_{t+1}, z) (the last
  row, whose next observation is not recorded, repeats the final progress), plus ``--success-bonus``
  on the last row of a successful episode (``next.success`` on its last row, or every episode when the
  dataset has no ``next.success``: LeRobot recordings are normally demonstrations). An existing
  ``next.reward`` column is replaced.

Statistics (min, max, mean, std, count; plus the q01..q99 quantiles where the input's stats have them):
v2.1 per episode in ``meta/episodes_stats.jsonl`` (and ``meta/stats.json`` when present); v3.0 in the
``stats/<feature>/<stat>`` columns of ``meta/episodes/*.parquet`` and aggregated in ``meta/stats.json``.

The input is never written. Per-episode results go to ``<out>/.annotate/`` as they are made (each file
atomically), so a killed run continues where it stopped; the dataset files are assembled at the end
(each written to a temporary name and renamed), ``meta/info.json`` last.

The package, one idea a file: files.py (the column names, AnnotateError, atomic writes), annotator.py
(Annotator: inputs, phase 1, the run; ``annotate``), dataset.py (phase 2, the new dataset: DatasetWriter),
cli.py (``main``); __main__.py runs ``main``. Every name is importable from ``rewind_jax.annotate`` as before.
"""

from rewind_jax.annotate.annotator import Annotator, _leaves, annotate, episode_labels  # noqa: F401
from rewind_jax.annotate.cli import main  # noqa: F401
from rewind_jax.annotate.dataset import (DatasetWriter, _hf_metadata, _write_row_group_per_episode,  # noqa: F401
                                         feature_stats)
from rewind_jax.annotate.files import (PROGRESS_KEY, QUANTILES, REWARD_KEY, SCALAR_FEATURE, WORK_DIR,  # noqa: F401
                                       AnnotateError, _glob, _read_json, _save_npy, _sha, _write_json)
