"""Episode videos with the reward curve drawn beside the frames (mp4 via imageio-ffmpeg, gif fallback).

The curve panel is rendered once with matplotlib; each video frame then only copies it, fades the
not-yet-reached part and draws a cursor in numpy, so a 500-step episode takes about a second.
"""

from __future__ import annotations

import os

import numpy as np


def _as_rgb_frames(frames) -> np.ndarray:
    f = np.asarray(frames)
    if f.ndim == 3:
        f = np.repeat(f[..., None], 3, axis=-1)
    if f.ndim != 4 or f.shape[-1] not in (1, 3, 4):
        raise ValueError(f"frames: expected (T, H, W, 3) images, found shape {f.shape}")
    if f.shape[-1] == 1:
        f = np.repeat(f, 3, axis=-1)
    f = f[..., :3]
    if f.dtype != np.uint8:
        if np.issubdtype(f.dtype, np.floating) and f.size and float(np.nanmax(f)) <= 1.0 + 1e-6:
            f = f * 255.0  # floats in [0, 1]
        f = np.clip(np.nan_to_num(f), 0, 255).astype(np.uint8)
    return f


def _render_panel(rewards: np.ndarray, height: int, width: int, success_step, title, dpi: int = 100):
    """The full curve as an (height, width, 3) uint8 image plus a step -> pixel (x, y) mapping."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rewind_jax.eval.plots import draw_reward_curve

    fig = plt.figure(figsize=(width / dpi, height / dpi), dpi=dpi)
    ax = fig.add_axes((0.16, 0.14, 0.8, 0.74 if title else 0.8))
    draw_reward_curve(ax, rewards, success_step=success_step, title=title)
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    steps = np.arange(rewards.size, dtype=np.float64)
    xy = ax.transData.transform(np.stack([steps, rewards], axis=1))
    bbox = ax.get_window_extent()
    plt.close(fig)
    h = img.shape[0]
    px = np.clip(np.round(xy[:, 0]).astype(int), 0, img.shape[1] - 1)
    py = np.clip(np.round(h - xy[:, 1]).astype(int), 0, h - 1)  # display y is bottom-up
    box = (int(bbox.x0), int(h - bbox.y1), int(np.ceil(bbox.x1)), int(np.ceil(h - bbox.y0)))
    return img, px, py, box


def reward_video_frames(frames, rewards, success_step: int | None = None, title: str | None = None,
                        panel_width: int | None = None, block: int = 16) -> np.ndarray:
    """Compose each frame with the reward curve up to that step.

    Args:
      frames: (T, H, W, 3) uint8 (or floats in [0, 1], or (T, H, W) grayscale).
      rewards: (T,) reward of each prefix (entry t = reward after frame t).
      success_step: step index to mark as success (None: no marker).
      panel_width: width in pixels of the curve panel (default 1.3 x H, at least 240).
      block: output height/width are padded (white) to a multiple of this (16 for H.264).
    Returns:
      (T, H_out, W + panel_width (+ pad), 3) uint8, H_out = max(H, 160) rounded up to `block`.
    """
    f = _as_rgb_frames(frames)
    r = np.asarray(rewards, dtype=np.float64).reshape(-1)
    if r.shape[0] != f.shape[0] or r.shape[0] == 0:
        raise ValueError(f"rewards: expected one reward per frame ({f.shape[0]}), found {r.shape[0]}")
    if not np.all(np.isfinite(r)):
        raise ValueError("rewards: expected finite values, found nan/inf")
    t, h, w = f.shape[:3]
    out_h = -(-max(h, 160) // block) * block
    pw = panel_width or max(240, int(1.3 * out_h))
    out_w = -(-(w + pw) // block) * block
    pw = out_w - w
    panel, px, py, (x0, y0, x1, y1) = _render_panel(r, out_h, pw, success_step, title)
    panel = panel[:out_h, :pw]
    out = np.full((t, out_h, out_w, 3), 255, np.uint8)
    top = (out_h - h) // 2
    out[:, top:top + h, :w] = f
    for i in range(t):
        p = panel.copy()
        c = int(px[i])
        # Fade the future part of the curve so the reward "draws itself" as the video plays.
        fut = p[y0:y1, c + 1:x1].astype(np.int32)
        p[y0:y1, c + 1:x1] = (255 - (255 - fut) // 4).astype(np.uint8)
        p[y0:y1, max(c - 1, 0):c + 1] = (214, 39, 40)  # cursor
        yy = int(py[i])
        p[max(yy - 3, 0):yy + 4, max(c - 3, 0):c + 4] = (214, 39, 40)
        out[i, :, w:] = p
    return out


def write_video(images: np.ndarray, path, fps: float = 15.0) -> str:
    """Write (T, H, W, 3) uint8 images as mp4 (libx264) or gif (by suffix). If mp4 encoding is
    unavailable (no ffmpeg), writes a gif next to it instead. Returns the path written."""
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    images = _as_rgb_frames(images)
    if fps <= 0:
        raise ValueError(f"fps: expected a positive frame rate, found {fps}")
    if not path.lower().endswith(".gif"):
        try:
            import imageio.v2 as iio

            with iio.get_writer(path, format="FFMPEG", mode="I", fps=fps, codec="libx264",
                                macro_block_size=1, ffmpeg_log_level="error") as writer:
                for im in images:
                    writer.append_data(im)
            return path
        except (ImportError, RuntimeError, OSError, ValueError):
            if os.path.exists(path):
                os.remove(path)
            path = os.path.splitext(path)[0] + ".gif"
    import imageio.v3 as iio3

    iio3.imwrite(path, images, extension=".gif", duration=1000.0 / fps, loop=0)
    return path


def write_reward_video(frames, rewards, path, fps: float = 15.0, success_step: int | None = None,
                       title: str | None = None) -> str:
    """The video people share: frames on the left, the reward curve growing on the right.

    Args:
      frames: (T, H, W, 3) uint8 episode frames. rewards: (T,) per-step (prefix) rewards.
      path: .mp4 (gif fallback if ffmpeg is missing) or .gif.
    Returns:
      the path written (its suffix may differ from `path` after a fallback).
    """
    return write_video(reward_video_frames(frames, rewards, success_step=success_step, title=title), path, fps)
