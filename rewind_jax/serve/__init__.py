"""HTTP reward server: a ReWiND reward model behind FastAPI + uvicorn, with dynamic batching.

    python -m rewind_jax.serve --model models/rewind-mw [--host 127.0.0.1 --port 8000]

Endpoints:

- ``POST /reward``: an instruction and a clip -> per-frame progress. The instruction is ``instruction``
  (text: one of the model's training instructions or task names is looked up, anything else goes through
  the model's text encoder when this server has it) or ``instruction_embedding`` (text_dim floats). The
  clip is ``frame_embeddings`` (n, frame_dim), ``images`` (PNG/JPEG; models on an image encoder) or
  ``states`` (models on the state encoder), n from 1 to ``--max-frames``. ``mode`` "all" (default) returns
  ``progress``: n values, entry t = R(o_0..o_t, z) (n <= num_frames: the model's outputs on the clip
  itself; longer: every prefix resampled to num_frames, as in training); "last" returns only
  ``reward`` = R(o_0..o_{n-1}, z), one model row. Bodies:
    * ``application/json``: {"instruction": str | "instruction_embedding": [..], "frame_embeddings":
      [[..], ..] | "images": [base64, ..] | "states": [[..], ..], "mode": "all" | "last"}
    * ``application/x-npz``: an .npz with the same names (``instruction`` a 0-d string array)
    * ``application/x-npy``: one array, frame embeddings (float, (n, frame_dim)) or images (uint8, (n, H,
      W, 3)), or states with ``?input=states``; ``?instruction=...&mode=...`` in the query
  The answer is JSON ({"progress": [...], "reward": ..., "num_frames": n, "mode": ...}), or the progress
  as .npy when the request says ``Accept: application/x-npy``.
- ``GET /health``; ``GET /info``: the model card's fields and this server's limits.

Bad requests get a 4xx with {"error": message} naming the field: 400 unreadable body (JSON, .npz, .npy,
base64, image, query string), 408 a body that stalls for ``--body-timeout-s``, 413 too large (the body,
an .npz or images that would unpack past 4x ``--max-body-mb``, more than ``--max-frames`` frames, an
instruction of over 4,096 characters), 415 unknown content type, 422 wrong shapes, dtypes, values
(non-finite, or too large for a finite answer) or fields, 503 shutting down or queue full. ``task`` is
accepted as another name for ``instruction``. A 500 is a bug: its traceback goes to the server's log.

Dynamic batching: each request becomes model rows (clips of num_frames frames); a single worker gathers
the rows of concurrent requests, up to ``--max-batch`` rows or ``--max-wait-ms`` after the first, into
one device call padded to a power of two (the compiled shapes are fixed: 1, 2, 4, .., max batch, all
compiled at start-up). ``--no-batching`` runs every request in a call of its own (the baseline of
bench/serve.py). Device work runs in one thread beside the event loop, so requests keep being read and
parsed while the device computes.

The package, one idea a file: config.py (ServeConfig, ApiError), parsing.py (request bodies, plan_rows),
batching.py (Batcher), service.py (RewardService, reward_response), app.py (RewardApp, create_app, main);
__main__.py runs ``main``. Every name is importable from ``rewind_jax.serve`` as before.
"""

from rewind_jax.serve.app import RewardApp, _Stopped, create_app, main  # noqa: F401
from rewind_jax.serve.batching import Batcher, _Piece  # noqa: F401
from rewind_jax.serve.config import ApiError, ServeConfig  # noqa: F401
from rewind_jax.serve.parsing import (CLIP_FIELDS, _NPY_HEADER, _NPY_MAGIC, _NPZ_MAGIC, _decode_images,  # noqa: F401
                                      _float_array, _text_field, load_npy, load_npz, parse_request, plan_rows)
from rewind_jax.serve.service import RewardService, _compiled_shapes, reward_response  # noqa: F401
