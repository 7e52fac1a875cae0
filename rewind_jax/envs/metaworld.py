"""MetaWorld (v3, ``mujoco`` bindings) as the ReWiND benchmark sees it: one fixed task variation per env.

    env = MetaWorldEnv("door-open", seed=3, config=MetaWorldConfig())
    obs, info = env.reset()                    # obs: {"image": (224,224,3) uint8, "proprio": (4,), "state": (39,)}
    obs, r, terminated, truncated, info = env.step(env.scripted_action(obs))

Task variation. The paper's task names (``door-open``) map to MetaWorld v3 classes (``door-open-v3``,
see ``v3_name``). The seed fixes the task variation (object / goal placement): the env's own
``np_random`` is seeded and draws one reset vector through the env's own reset (so the per-task
rejection loops, e.g. "goal not on top of the object", hold), then the vector is frozen, exactly like a
``metaworld.MT1(name, seed).train_tasks[0]`` + ``set_task`` but without MT1's 50 resets (~1 s per env)
and without touching numpy's global RNG. ``reset()`` therefore always returns the same initial state.
The goal is observable in ``state[36:39]`` (MetaWorld's MT setting; the scripted policies read it);
the policy input of the paper is image + ``proprio`` only, so nothing downstream has to use it.

Episode ends. ``terminated`` = the env's ``info["success"]`` (when ``terminate_on_success``);
``truncated`` = ``horizon`` steps taken without termination. Exactly one of them is True on the last
step. Stepping an ended episode raises; call ``reset()``.

Rendering. Camera ``corner2`` renders 640x480 and is centre-cropped to 224x224 (no resize), as in the
paper (``render_mode="crop"``); the default ``render_mode="direct"`` renders the 224x224 centre directly with the camera's vertical field of
view narrowed so its pixels see exactly the crop's rays (tested against the crop). The corner cameras
come out rotated by 180 degrees; ``upright=True`` (default) returns ``img[::-1, ::-1]`` of the raw
view, ``upright=False`` the release's orientation. ``fast_render`` turns off multisampling, shadows
and reflections (about 6x faster with software GL). The GL backend is ``MUJOCO_GL`` when set, else
EGL, then OSMesa; ``render_settings()`` records what was used (store it with any dataset).
"""

from __future__ import annotations

import atexit
import dataclasses
import math
import os
import warnings
import weakref
from typing import Any, Literal

import numpy as np

TRAIN_TASKS: tuple[str, ...] = (
    "button-press", "button-press-topdown-wall", "coffee-pull", "dial-turn", "door-open", "door-unlock",
    "drawer-close", "faucet-open", "handle-press", "handle-pull-side", "peg-insert-side", "pick-place",
    "plate-slide", "plate-slide-back-side", "push", "reach", "stick-push", "stick-pull", "window-open",
    "hand-insert",
)
"""The 20 tasks whose demos train the reward model (paper / REFERENCE §5)."""

EVAL_TASKS: tuple[str, ...] = (
    "window-close", "sweep-into", "soccer", "reach-wall", "push-back", "plate-slide-side",
    "plate-slide-back", "pick-place-wall", "handle-pull", "handle-press-side", "faucet-close", "door-lock",
    "door-close", "coffee-push", "coffee-button", "button-press-wall", "button-press-topdown",
)
"""The 17 unseen tasks of the reward evaluation."""

POLICY_TASKS: tuple[str, ...] = (
    "window-close", "reach-wall", "faucet-close", "coffee-button", "button-press-wall", "door-lock",
    "handle-press-side", "sweep-into",
)
"""The 8 unseen tasks of the online policy fine-tuning (a subset of EVAL_TASKS)."""

ALL_TASKS: tuple[str, ...] = TRAIN_TASKS + EVAL_TASKS

STATE_DIM = 39
PROPRIO_DIM = 4
ACTION_DIM = 4


@dataclasses.dataclass(frozen=True)
class MetaWorldConfig:
    """How a MetaWorld env is built, rendered and ended."""

    camera: str = "corner2"
    """MuJoCo camera name the image comes from."""
    render: bool = True
    """Render an image per observation; False gives state-only observations (no "image" key)."""
    render_mode: Literal["crop", "direct"] = "direct"
    """"crop": render render_width x render_height and take the centre image_size crop (the paper);
    "direct": render image_size x image_size with the field of view narrowed to the same centre rays
    (same image to within rasterisation rounding, ~2.5x faster)."""
    render_width: int = 640
    """Full render width in pixels (crop mode; also defines the direct mode's field of view)."""
    render_height: int = 480
    """Full render height in pixels (crop mode; also defines the direct mode's field of view)."""
    image_size: int = 224
    """Side of the square image returned in obs["image"], pixels."""
    upright: bool = True
    """Return the upright view (raw[::-1, ::-1]); False keeps the release's 180-degree-rotated view."""
    fast_render: bool = True
    """No multisampling, shadows or reflections: ~6x faster software rendering, slightly flatter images."""
    gl_backend: Literal["auto", "egl", "osmesa", "glfw"] = "auto"
    """OpenGL backend: "auto" = MUJOCO_GL if set, else EGL, then OSMesa."""
    horizon: int = 128
    """Steps after which an episode is truncated (the policy horizon; demos use 500, the env's limit)."""
    terminate_on_success: bool = True
    """End the episode (terminated=True) on the first step whose info["success"] is set."""
    train_seeds: tuple[int, int] = (0, 10_000)
    """Half-open seed range [lo, hi) for task variations of demos and training rollouts."""
    eval_seeds: tuple[int, int] = (10_000, 20_000)
    """Half-open seed range [lo, hi) for evaluation variations; disjoint from train_seeds."""

    def validate(self) -> None:
        """Raise ValueError naming the field when a value is out of range."""
        if self.render_mode not in ("crop", "direct"):
            raise ValueError(f"MetaWorldConfig.render_mode: expected 'crop' or 'direct', got {self.render_mode!r}")
        if self.gl_backend not in ("auto", "egl", "osmesa", "glfw"):
            raise ValueError(f"MetaWorldConfig.gl_backend: expected auto/egl/osmesa/glfw, got {self.gl_backend!r}")
        if not 0 < self.image_size <= min(self.render_width, self.render_height):
            raise ValueError(f"MetaWorldConfig.image_size: expected 0 < {self.image_size} <= "
                             f"min(render_width, render_height) = {min(self.render_width, self.render_height)}")
        if (self.render_width - self.image_size) % 2 or (self.render_height - self.image_size) % 2:
            raise ValueError("MetaWorldConfig: render_width - image_size and render_height - image_size must be "
                             f"even for an exact centre crop, got {self.render_width}, {self.render_height}, "
                             f"{self.image_size}")
        if self.horizon < 1:
            raise ValueError(f"MetaWorldConfig.horizon: expected >= 1, got {self.horizon}")
        for name in ("train_seeds", "eval_seeds"):
            lo, hi = getattr(self, name)
            if not 0 <= lo < hi:
                raise ValueError(f"MetaWorldConfig.{name}: expected 0 <= lo < hi, got {(lo, hi)}")
        (a, b), (c, d) = self.train_seeds, self.eval_seeds
        if a < d and c < b:
            raise ValueError(f"MetaWorldConfig: train_seeds {self.train_seeds} and eval_seeds {self.eval_seeds} overlap")


def v3_name(task: str) -> str:
    """Paper task name -> MetaWorld v3 env name ("door-open" -> "door-open-v3"); validates the name."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    name = task if task.endswith("-v3") else f"{task}-v3"
    if name not in ALL_V3_ENVIRONMENTS:
        known = sorted(n[:-3] for n in ALL_V3_ENVIRONMENTS)
        raise ValueError(f"unknown MetaWorld task {task!r}; expected one of {known}")
    return name


# -- rendering ------------------------------------------------------------------------------------

_LIVE_RENDERERS: "weakref.WeakSet[_Renderer]" = weakref.WeakSet()
_ATEXIT_REGISTERED = False
_GL_CLASS: dict[str, Any] = {}


def _close_all_renderers() -> None:
    # Runs before EGL's own atexit eglTerminate (atexit is LIFO), so contexts are freed cleanly.
    for r in list(_LIVE_RENDERERS):
        r.close()


def gl_context_class(backend: str = "auto"):
    """(name, GLContext class) of a working headless OpenGL backend; raises with what was tried.

    Sets MUJOCO_GL=egl only if the user has not chosen one, before anything imports mujoco rendering.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    if backend == "auto":
        env = os.environ.get("MUJOCO_GL", "").lower().strip()
        order = [b for b in dict.fromkeys([env, "egl", "osmesa"]) if b in ("egl", "osmesa", "glfw")]
    else:
        order = [backend]
    if tuple(order) in _GL_CLASS:
        return _GL_CLASS[tuple(order)]
    errors = []
    for name in order:
        try:
            if name == "egl":
                from mujoco.egl import GLContext
            elif name == "osmesa":
                from mujoco.osmesa import GLContext
            else:
                from mujoco.glfw import GLContext
            ctx = GLContext(8, 8)  # probe: creating a context is what fails on a machine without the driver
            ctx.free()
            _GL_CLASS[tuple(order)] = (name, GLContext)
            return name, GLContext
        except Exception as e:  # noqa: BLE001 - any failure means "try the next backend"
            errors.append(f"{name}: {type(e).__name__}: {e}")
    raise RuntimeError(
        "no working OpenGL backend for MuJoCo rendering (tried " + "; ".join(errors) + "). "
        "EGL needs libEGL (Mesa's libegl1 or an NVIDIA driver); OSMesa needs libosmesa6; choose one with "
        "MUJOCO_GL=egl|osmesa, or pass render=False for state-only episodes.")


class _Renderer:
    """Offscreen renderer of one camera into (image_size, image_size, 3) uint8, with its own GL context."""

    def __init__(self, model, config: MetaWorldConfig):
        import mujoco

        global _ATEXIT_REGISTERED
        self.config = config
        self.backend, gl_cls = gl_context_class(config.gl_backend)
        self._model = model
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, config.camera)
        if cam_id < 0:
            names = [model.camera(i).name for i in range(model.ncam)]
            raise ValueError(f"MetaWorldConfig.camera: no camera {config.camera!r} in the model (has {names})")
        self.full_fovy = float(model.cam_fovy[cam_id])
        if config.render_mode == "direct":
            # Same focal length in pixels as the full render, so each of the 224 pixels is a crop pixel's ray.
            half = math.tan(math.radians(self.full_fovy) / 2) * config.image_size / config.render_height
            model.cam_fovy[cam_id] = math.degrees(2 * math.atan(half))
            self.width = self.height = config.image_size
        else:
            self.width, self.height = config.render_width, config.render_height
        self.fovy = float(model.cam_fovy[cam_id])
        if config.fast_render:
            model.vis.quality.offsamples = 0
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        self._gl = gl_cls(self.width, self.height)
        self._gl.make_current()
        self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._scene = mujoco.MjvScene(model, maxgeom=2000)
        if config.fast_render:
            self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._opt = mujoco.MjvOption()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = cam_id
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)
        self._buf = np.empty((self.height, self.width, 3), np.uint8)
        _LIVE_RENDERERS.add(self)
        if not _ATEXIT_REGISTERED:
            atexit.register(_close_all_renderers)
            _ATEXIT_REGISTERED = True

    def render(self, data) -> np.ndarray:
        """The current scene as (image_size, image_size, 3) uint8, upright unless config.upright=False."""
        import mujoco

        if self._ctx is None:
            raise RuntimeError("renderer used after close()")
        self._gl.make_current()
        mujoco.mjv_updateScene(self._model, data, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL,
                               self._scene)
        mujoco.mjr_render(self._rect, self._scene, self._ctx)
        mujoco.mjr_readPixels(self._buf, None, self._rect, self._ctx)
        # GL rows start at the bottom: raw view = buf[::-1]; the upright view = raw[::-1, ::-1] = buf[:, ::-1].
        img = self._buf[:, ::-1] if self.config.upright else self._buf[::-1]
        s = self.config.image_size
        top, left = (self.height - s) // 2, (self.width - s) // 2
        return np.ascontiguousarray(img[top:top + s, left:left + s])

    def close(self) -> None:
        if getattr(self, "_ctx", None) is not None:
            try:
                self._gl.make_current()
                self._ctx.free()
            finally:
                self._ctx = None
                self._gl.free()
        _LIVE_RENDERERS.discard(self)


# -- environment ----------------------------------------------------------------------------------

class MetaWorldEnv:
    """One MetaWorld task with one fixed variation (``seed``); gymnasium-style reset/step.

    obs: {"image": (S, S, 3) uint8 (absent when config.render=False), "proprio": (4,) float32 = hand
    xyz (m) + gripper opening, "state": (39,) float32 = MetaWorld's observation (goal in [36:39])}.
    action: (4,) float32 in [-1, 1]: hand xyz displacement (x 1 cm) and gripper effort.
    """

    def __init__(self, task: str, seed: int, config: MetaWorldConfig = MetaWorldConfig()):
        config.validate()
        self.task = task
        self.v3 = v3_name(task)
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"MetaWorldEnv seed: expected a non-negative int, got {seed!r}")
        self.seed = int(seed)
        self.config = config
        if config.render:
            gl_context_class(config.gl_backend)  # chooses MUJOCO_GL before metaworld imports mujoco
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS
        from metaworld.policies import ENV_POLICY_MAP

        env = ALL_V3_ENVIRONMENTS[self.v3]()
        env._partially_observable = False  # goal in obs[36:39]; the scripted policies need it
        try:
            del env.sawyer_observation_space  # cached with the goal zeroed; observations are clipped to it
        except AttributeError:
            pass
        env._set_task_called = True
        env.seed(self.seed)
        env.seeded_rand_vec = True  # draw the variation from env.np_random, not numpy's global RNG
        env._freeze_rand_vec = False
        env.reset()
        env._freeze_rand_vec = True  # every later reset reuses this variation
        env.max_path_length = 1 << 30  # horizon is ours; MetaWorld raises when stepping past its own
        self._env = env
        self.rand_vec = np.array(env._last_rand_vec, np.float64)
        self._policy = ENV_POLICY_MAP[self.v3]()
        self._renderer = _Renderer(env.model, config) if config.render else None
        self._t = 0
        self._done = True

    # gymnasium-like API ---------------------------------------------------------------------------
    def reset(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode at this env's fixed variation -> (obs, info)."""
        raw, _ = self._env.reset()
        self._t = 0
        self._done = False
        self._raw = raw
        return self._obs(raw), {"success": False, "t": 0}

    def step(self, action) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Apply a (4,) action -> (obs, reward (env dense reward, 0..10), terminated, truncated, info)."""
        if self._done:
            raise RuntimeError(f"MetaWorldEnv({self.task!r}, seed={self.seed}): step() on an ended or "
                               "un-reset episode; call reset() first")
        a = np.asarray(action, np.float32)
        if a.shape != (ACTION_DIM,):
            raise ValueError(f"MetaWorldEnv.step: expected action shape (4,), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"MetaWorldEnv.step: non-finite action {a}")
        raw, reward, _, _, env_info = self._env.step(np.clip(a, -1.0, 1.0))
        self._raw = raw
        self._t += 1
        success = bool(env_info["success"])
        terminated = success and self.config.terminate_on_success
        truncated = (not terminated) and self._t >= self.config.horizon
        self._done = terminated or truncated
        info = {k: float(v) for k, v in env_info.items()}
        info["success"] = success
        info["t"] = self._t
        return self._obs(raw), float(reward), terminated, truncated, info

    def scripted_action(self, obs: dict[str, np.ndarray] | None = None) -> np.ndarray:
        """MetaWorld's scripted policy for this task at ``obs`` (default: the current obs) -> (4,) float32."""
        state = self._raw if obs is None else np.asarray(obs["state"], np.float64)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # policies warn that their gains exceed the clip
            a = self._policy.get_action(state)
        return np.clip(a, -1.0, 1.0).astype(np.float32)

    def hold_action(self, gripper: float = 0.0) -> np.ndarray:
        """Action that stops the hand where it is: pulls the mocap target (which leads the hand) back onto
        the hand, with gripper effort ``gripper`` -> (4,) float32. Zero xyz would let the hand keep moving."""
        hand = self._env.get_endeff_pos()
        delta = (hand - self._env.data.mocap_pos[0]) / self._env.action_scale
        return np.append(np.clip(delta, -1.0, 1.0), np.clip(gripper, -1.0, 1.0)).astype(np.float32)

    def render(self) -> np.ndarray:
        """The current frame, (image_size, image_size, 3) uint8; requires config.render."""
        if self._renderer is None:
            raise RuntimeError("MetaWorldEnv.render: config.render is False")
        return self._renderer.render(self._env.data)

    def render_settings(self) -> dict[str, Any]:
        """JSON-able description of how frames are made (store it with datasets)."""
        c = self.config
        out = {"camera": c.camera, "render": c.render, "render_mode": c.render_mode,
               "render_size": [c.render_width, c.render_height], "image_size": c.image_size,
               "upright": c.upright, "fast_render": c.fast_render}
        if self._renderer is not None:
            import mujoco

            out.update(gl_backend=self._renderer.backend, fovy_full=self._renderer.full_fovy,
                       fovy_used=self._renderer.fovy, offsamples=int(self._env.model.vis.quality.offsamples),
                       shadows=not c.fast_render, reflections=not c.fast_render, mujoco=mujoco.__version__)
        return out

    @property
    def t(self) -> int:
        """Steps taken in the current episode."""
        return self._t

    @property
    def mj_data(self):
        """The underlying ``mujoco.MjData`` (read-only use: analysis, extra renders)."""
        return self._env.data

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._env.close()

    def __enter__(self) -> "MetaWorldEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _obs(self, raw: np.ndarray) -> dict[str, np.ndarray]:
        state = np.asarray(raw, np.float32)
        obs = {"proprio": state[:PROPRIO_DIM].copy(), "state": state}
        if self._renderer is not None:
            obs["image"] = self._renderer.render(self._env.data)
        return obs
