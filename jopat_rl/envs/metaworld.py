"""Meta-World (v3) tasks as TorchRL envs: RGB frames, the 39-d state and a success flag.

The env follows the jopat-rl key contract (:mod:`jopat_rl.keys`):

* ``"pixels"``  uint8 ``[3, H, W]`` from the chosen camera (``corner*`` views are rotated
  by 180 degrees so they come out upright);
* ``"state"``   float32 ``[39]``, Meta-World's raw observation (hand, gripper, objects,
  previous frame, goal), which the scripted experts read;
* ``("next", "success")`` bool ``[1]``;
* with several cameras (``cameras=("corner", "gripperPOV")``, for a ``JOPATConfig.num_views = 2``
  model): ``"views"`` uint8 ``[V, 3, H, W]``, every camera at the same size, each upright by the rule
  above (``corner*`` rotated, ``gripperPOV`` as rendered), in the given order; ``"pixels"`` is view 0
  (the tracked camera, whose ``"sim"`` camera entries are given), and ``frame_history`` stacks ``"views"``
  into ``"pixels_history"`` ``[N, V, 3, H, W]``, the layout the model trains on.

An episode is ``terminated`` on success (unless ``terminate_on_success=False``) and
``truncated`` after ``max_steps`` (500 by default, Meta-World's horizon).

Layouts are reproducible: the env builds ``metaworld.MT1(task, seed=seed)`` once and,
at every reset, picks one of its 50 ``train_tasks`` with an RNG seeded by
``seed`` (re-seed it with :meth:`~torchrl.envs.EnvBase.set_seed`), or always the same
one when ``layout=i`` is given (``env.layout = i`` changes it for the following resets);
the choice goes through ``env.set_task``.

Camera convention: the ``corner*`` cameras, which Meta-World renders upside-down, come out
upright; ``("sim", "cam_extrinsics")`` and the simulator ground-truth tracker
(:meth:`~jopat_rl.tracks.sim_ground_truth.SimGroundTruthTracker.from_env`) use the same
rotated image, so frames, camera model and tracks agree. Every jopat-rl data path for
Meta-World (:class:`~jopat_rl.data.sources.MetaWorldExpertSource`, :func:`~jopat_rl.data.collect.collect_demos`)
records this env's frames, so a policy trained on them is evaluated in this env with its defaults.

Example:
    >>> import os; os.environ.setdefault("MUJOCO_GL", "egl")
    'egl'
    >>> from torchrl.envs.utils import check_env_specs
    >>> from jopat_rl.envs import make_metaworld_env
    >>> env = make_metaworld_env("reach-v3", seed=0, image_size=64)
    >>> check_env_specs(env)
    >>> td = env.rollout(3)
    >>> td["pixels"].shape, td["next", "success"].dtype
    (torch.Size([3, 3, 64, 64]), torch.bool)
    >>> env.close()
"""

from __future__ import annotations

import functools
from typing import Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from jopat_rl.envs.rendering import (
    close_renderer,
    default_headless_gl,
    make_renderer,
)
from jopat_rl.envs.sim_state import SIM_STATE, read_sim_state, sim_state_spec
from jopat_rl.envs.specs import (
    done_spec,
    image_hw,
    pixels_spec,
    read_action,
    reset_flags,
    reward_spec,
    step_flags,
    success_spec,
)
from jopat_rl.keys import PIXELS, STATE, SUCCESS, VIEWS

__all__ = ["MetaWorldEnv", "make_metaworld_env", "METAWORLD_CAMERAS"]

METAWORLD_CAMERAS = ("topview", "corner", "corner2", "corner3", "corner4", "behindGripper", "gripperPOV")
_STATE_DIM = 39


@functools.lru_cache(maxsize=64)
def _mt1(task: str, seed: int):
    """``metaworld.MT1(task, seed=seed)``, built once per process: it samples its 50 layouts by
    resetting a simulator 50 times (about 0.5 s), and it is read-only data afterwards (the env builds
    its own simulator from ``train_classes`` and reads layouts from ``train_tasks``), so envs of the
    same task and seed (an evaluation batch, a data collection) share it."""
    import metaworld

    return metaworld.MT1(task, seed=seed)


class MetaWorldEnv(EnvBase):
    """One Meta-World v3 task as a TorchRL env (see the module docstring for the keys).

    Args:
        task: Meta-World task name, e.g. ``"reach-v3"``.
        seed: Seeds ``metaworld.MT1`` (the 50 layouts) and the layout-picking RNG.
        camera: one of :data:`METAWORLD_CAMERAS`.
        cameras: several of them (``"views"`` ``[V, 3, H, W]``, view 0 = ``"pixels"``), in place of
            ``camera``; ``rotate_180`` (or its ``corner*`` default) applies to each camera.
        image_size: ``int`` or ``(H, W)``; 224 by default.
        max_steps: episode horizon, 500 (Meta-World's ``max_path_length``) by default.
        pixels: render ``"pixels"``; ``False`` gives a much faster state-only env.
        layout: fix the layout to ``MT1.train_tasks[layout]`` instead of sampling it.
        terminate_on_success: end the episode (``terminated``) at the first success.
        fast_render: no MSAA, shadows or reflections (default). ``False`` restores
            MuJoCo's quality defaults, at 5-15x the rendering cost on CPU.
        rotate_180: rotate frames by 180 degrees; ``None`` (default) does it for the
            ``corner*`` cameras, which Meta-World renders upside-down.
        sim_state: also output the ground-truth simulator state under ``"sim"``:
            ``body_xpos [nbody, 3]``, ``body_xquat [nbody, 4]`` (w, x, y, z), ``qpos``,
            ``qvel``, and the camera's ``cam_intrinsics [3, 3]`` (pixels) and
            ``cam_extrinsics [4, 4]`` (world-to-camera, OpenCV axes, consistent with the
            rotated image), enough to project points into ``"pixels"``; and
            ``physics_state`` float64 (:func:`~jopat_rl.tracks.sim_ground_truth.get_physics_state`),
            from which the ground-truth tracker re-renders depth and segmentation
            (:meth:`~jopat_rl.tracks.sim_ground_truth.SimGroundTruthTracker.observe_state`).
        perturbations: OOD perturbations (:mod:`jopat_rl.envs.perturbations`), seeded with
            ``seed`` (re-seeded by ``set_seed``); model edits are compiled in at construction.
    """

    batch_locked = True

    def __init__(
        self,
        task: str = "reach-v3",
        seed: int = 0,
        camera: str = "corner",
        image_size: int | Sequence[int] = 224,
        max_steps: int | None = None,
        pixels: bool = True,
        layout: int | None = None,
        terminate_on_success: bool = True,
        fast_render: bool = True,
        rotate_180: bool | None = None,
        sim_state: bool = False,
        device: str | torch.device = "cpu",
        perturbations: Sequence = (),
        cameras: Sequence[str] | None = None,
    ):
        super().__init__(device=device, batch_size=torch.Size([]))
        default_headless_gl()
        if isinstance(cameras, str):
            cameras = [cameras]
        cameras = tuple(cameras) if cameras is not None else (camera,)
        if not cameras:
            raise ValueError("cameras must name at least one camera")
        for cam in cameras:
            if cam not in METAWORLD_CAMERAS:
                raise ValueError(f"camera must be one of {METAWORLD_CAMERAS}, got {cam!r}")
        self.task = task
        self.cameras = cameras  # view 0 is the tracked camera, "pixels"
        self.camera = camera = cameras[0]
        self.height, self.width = image_hw(image_size)
        self.use_pixels = pixels
        self.terminate_on_success = terminate_on_success
        self._rotations = tuple(c.startswith("corner") if rotate_180 is None else bool(rotate_180) for c in cameras)
        self.rotate_180 = self._rotations[0]  # the tracked camera's
        self.use_sim_state = sim_state
        self.fast_render = fast_render
        try:
            self._benchmark = _mt1(task, seed)
        except (KeyError, ValueError) as err:
            raise ValueError(f"unknown Meta-World task {task!r}: {err}") from err
        self._tasks = list(self._benchmark.train_tasks)
        self.layout = layout  # validated by the property
        self._env = self._benchmark.train_classes[task]()
        self._env.set_task(self._tasks[0 if layout is None else self.layout])
        from jopat_rl.envs.perturbations import PerturbationSet

        self.perturbations = PerturbationSet(perturbations, seed)
        self.perturbations.build(self)  # MjSpec edits (inserted bodies) before anything is rendered
        self.max_steps = int(max_steps if max_steps is not None else self._env.max_path_length)
        self._env.max_path_length = self.max_steps
        self._renderer = None
        self._rng = np.random.default_rng(seed)
        self.current_layout: int | None = None
        self._make_specs()

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        obs = {
            STATE: Unbounded(shape=(_STATE_DIM,), dtype=torch.float32, device=self.device),
            SUCCESS: success_spec(self.device),
        }
        if self.use_pixels:
            obs[PIXELS] = pixels_spec(self.height, self.width, self.device)
            if len(self.cameras) > 1:
                obs[VIEWS] = Bounded(0, 255, shape=(len(self.cameras), 3, self.height, self.width), dtype=torch.uint8,
                                     device=self.device)
        if self.use_sim_state:
            obs[SIM_STATE] = sim_state_spec(self._env.model, self.device)
        self.observation_spec = Composite(obs, device=self.device)
        self.action_spec = Bounded(-1.0, 1.0, shape=(4,), dtype=torch.float32, device=self.device)
        self.reward_spec = reward_spec(self.device)
        self.done_spec = done_spec(self.device)

    # ------------------------------------------------------------- properties
    @property
    def layout(self) -> int | None:
        """The ``MT1.train_tasks`` index every reset uses (``None``: drawn by the seeded RNG)."""
        return self._layout

    @layout.setter
    def layout(self, value: int | None) -> None:
        if value is not None and not 0 <= int(value) < len(self._tasks):
            raise ValueError(f"layout must be in [0, {len(self._tasks)}), got {value}")
        self._layout = None if value is None else int(value)

    @property
    def num_layouts(self) -> int:
        """How many layouts ``MT1(task, seed)`` has (50)."""
        return len(self._tasks)

    @property
    def fps(self) -> float:
        """Control rate: one env step is ``frame_skip`` physics steps of ``opt.timestep``."""
        return float(1.0 / (self._env.model.opt.timestep * self._env.frame_skip))

    # -------------------------------------------------------------- rendering
    @property
    def mj_model(self):
        """The underlying ``mujoco.MjModel``."""
        return self._env.model

    @property
    def mj_data(self):
        """The underlying ``mujoco.MjData``."""
        return self._env.data

    def render_rgb(self, camera: str | None = None) -> np.ndarray:
        """The current frame of ``camera`` (default: view 0, ``"pixels"``) as ``uint8 [H, W, 3]`` (upright)."""
        camera = self.camera if camera is None else camera
        if camera not in self.cameras:
            raise ValueError(f"camera {camera!r}: this env renders {list(self.cameras)}")
        if self._renderer is None:
            self._renderer = make_renderer(self._env.model, self.height, self.width, fast=self.fast_render)
        self._renderer.update_scene(self._env.data, camera=camera)
        img = self._renderer.render()
        if self._rotations[self.cameras.index(camera)]:
            img = img[::-1, ::-1]
        return np.ascontiguousarray(img)

    def _observation(self, state: np.ndarray, success: bool) -> dict:
        out = {
            STATE: torch.as_tensor(np.asarray(state, dtype=np.float32), device=self.device),
            SUCCESS: torch.tensor([success], dtype=torch.bool, device=self.device),
        }
        if self.use_pixels:
            views = [torch.from_numpy(self.render_rgb(c)).permute(2, 0, 1) for c in self.cameras]
            out[PIXELS] = views[0].contiguous().to(self.device)
            if len(views) > 1:
                out[VIEWS] = torch.stack(views).to(self.device)
        if self.use_sim_state:
            out[SIM_STATE] = read_sim_state(self._env.model, self._env.data, self.camera, self.height, self.width,
                                            self.rotate_180, self.device)
        return out

    # ------------------------------------------------------------ EnvBase API
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        idx = self._layout if self._layout is not None else int(self._rng.integers(len(self._tasks)))
        self.current_layout = idx
        self._env.set_task(self._tasks[idx])
        self.perturbations.before_reset(self)
        state, _ = self._env.reset()
        self.perturbations.after_reset(self)
        out = self._observation(state, False)
        out.update(reset_flags(self.device))
        return TensorDict(out, batch_size=[], device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = np.clip(read_action(tensordict, 4), -1.0, 1.0)
        self.perturbations.before_step(self)
        state, reward, _, _, info = self._env.step(action)
        success = bool(info.get("success", 0.0) >= 1.0)
        terminated = success and self.terminate_on_success
        truncated = (not terminated) and self._env.curr_path_length >= self.max_steps
        out = self._observation(state, success)
        out.update(
            reward=torch.tensor([reward], dtype=torch.float32, device=self.device),
            **step_flags(terminated, truncated, self.device),
        )
        return TensorDict(out, batch_size=[], device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)
        self.perturbations.seed(seed)
        if seed is not None:
            self._env.seed(int(seed))

    def close(self, *, raise_if_closed: bool = True) -> None:
        close_renderer(self._renderer)
        self._renderer = None
        try:
            self._env.close()
        finally:
            super().close(raise_if_closed=raise_if_closed)


def make_metaworld_env(
    task: str = "reach-v3",
    seed: int = 0,
    camera: str = "corner",
    image_size: int | Sequence[int] = 224,
    *,
    frame_history: int = 0,
    config=None,
    **kwargs,
) -> EnvBase:
    """Build a :class:`MetaWorldEnv`; optionally add the two-frame ``"pixels_history"``.

    ``frame_history=N`` (N >= 2) appends torchrl ``CatFrames(N, dim=-4)`` writing
    ``"pixels_history"`` ``uint8 [N, 3, H, W]`` (see :func:`jopat_rl.transforms.frame_history`);
    with ``cameras=[...]`` (several) it stacks ``"views"`` instead: ``[N, V, 3, H, W]``.
    ``config``: the policy's ``JOPATConfig``; the env then gets the policy transforms of that config
    (its ``obs_history``, when ``frame_history`` is not given) and is checked against its
    ``num_views`` here, before any episode (:class:`~jopat_rl.transforms.ViewCheck`).
    Other keyword arguments go to :class:`MetaWorldEnv`.

    Example:
        >>> env = make_metaworld_env("push-v3", seed=1, image_size=64, frame_history=2)
        >>> env.reset()["pixels_history"].shape
        torch.Size([2, 3, 64, 64])
        >>> env.close()
        >>> env = make_metaworld_env("push-v3", image_size=64, frame_history=2, cameras=["corner", "gripperPOV"])
        >>> env.reset()["pixels_history"].shape  # [T, V, 3, H, W]
        torch.Size([2, 2, 3, 64, 64])
        >>> env.close()
    """
    if config is not None:  # refuse a camera count the model cannot read before building anything
        from jopat_rl.transforms import check_num_views

        cams = kwargs.get("cameras")
        check_num_views(config, [cams] if isinstance(cams, str) else list(cams or [camera]))
    env: EnvBase = MetaWorldEnv(task=task, seed=seed, camera=camera, image_size=image_size, **kwargs)
    from jopat_rl.transforms import attach_policy_transforms

    # no frame_history with a model: the model's own history
    history = frame_history or (config.obs_history if config is not None else 0)
    return attach_policy_transforms(env, config, history)
