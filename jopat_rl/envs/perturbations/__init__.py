"""Out-of-distribution perturbations for the Meta-World env: composable, seeded, simulator-level.

Each perturbation is a small config object (a dataclass) with up to four hooks that
:class:`~jopat_rl.envs.MetaWorldEnv` calls (``make_metaworld_env(..., perturbations=[...])``):

* ``edit_spec(spec, env)``          - edit the MuJoCo model (``mujoco.MjSpec``) **before** the
  simulation is built; the env recompiles the model once, at construction;
* ``before_reset(env, rng, state)`` - after the layout is chosen, before ``reset`` (e.g. the
  object range);
* ``after_reset(env, rng, state)``  - after ``reset`` (camera, lights, colours, body placement);
* ``before_step(env, rng, state)``  - before every ``step`` (fault injection).

The config object holds only what the user sets; what a perturbation remembers while an env
runs (the nominal camera pose, the original lights and colours, step counters) is the ``state``
its ``start(env)`` returns, one per env, kept by the env's :class:`PerturbationSet`. So one
config object or list serves many envs (an env factory) without the envs sharing state.

Every perturbation draws only from its own ``numpy`` generator, seeded from the env seed and the
perturbation's position in the list (:class:`PerturbationSet`), so the same seed gives the same
perturbed episodes, and adding a perturbation does not change the draws of the others.
Nothing here changes the dynamics of the task objects except :class:`WidenInitRange` (which
moves where they start) and :class:`SimFault` (which breaks the simulation on purpose).

Ground truth stays ground truth: the perturbations edit the very ``MjModel``/``MjData`` that is
rendered, so :class:`~jopat_rl.tracks.sim_ground_truth.SimGroundTruthTracker` (built on
``env.mj_model``) and the ``("sim", "cam_extrinsics")`` output see the jittered camera, and the
inserted bodies appear in its depth and segmentation renders (points behind an occluder become
invisible). ``tests/test_perturbations.py`` checks both.

Modules: :mod:`.base` (hooks, :class:`PerturbationSet`, :func:`rebuild_with_spec_edits`), one
module per mechanism (:mod:`.init_range`, :mod:`.bodies`, :mod:`.camera`, :mod:`.lighting`,
:mod:`.recolour`, :mod:`.faults`), :mod:`.registry` (the names below), and :mod:`.libero` (the
LIBERO OOD variants, built on LIBERO-PRO suites rather than these hooks).

Catalogue (the names are accepted by :func:`make_perturbation` / :func:`parse_perturbations`):

=====================  =============================================================================
``widen_init``         :class:`WidenInitRange`: object start xy = layout's + U(-margin, margin)
                       (``margin=0.05`` m: the initial-position range grows by 5 cm per side)
``occluder``           :class:`InsertBody` ``kind="occluder"``: a visual-only box on the
                       camera-target ray, ``fraction`` of the way from the target to the camera
``distractor``         :class:`InsertBody` ``kind="distractor"``: a visual-only object on the table
                       8-15 cm from the target, random colour
``camera_jitter``      :class:`CameraJitter`: camera position +-``pos`` m, rotation +-``rot_deg``
``lighting``           :class:`Lighting`: light intensities x U(lo, hi), light positions jittered
``recolour``           :class:`Recolour`: materials / static geoms tinted, textures swapped
``fault``              :class:`SimFault`: raise, or NaN the state, at step ``at_step`` (tests)
=====================  =============================================================================

Example:
    >>> import os; os.environ.setdefault("MUJOCO_GL", "egl")
    'egl'
    >>> from jopat_rl.envs import make_metaworld_env
    >>> env = make_metaworld_env("push-v3", seed=0, image_size=32,
    ...                          perturbations=parse_perturbations("occluder+camera_jitter"))
    >>> env.reset()["pixels"].shape
    torch.Size([3, 32, 32])
    >>> [p.name for p in env.perturbations]
    ['occluder', 'camera_jitter']
    >>> env.close()
"""
from jopat_rl.envs.perturbations.base import Perturbation, PerturbationSet, rebuild_with_spec_edits
from jopat_rl.envs.perturbations.bodies import InsertBody
from jopat_rl.envs.perturbations.camera import CameraJitter
from jopat_rl.envs.perturbations.faults import InjectedSimFault, SimFault
from jopat_rl.envs.perturbations.init_range import WidenInitRange
from jopat_rl.envs.perturbations.lighting import Lighting
from jopat_rl.envs.perturbations.recolour import Recolour
from jopat_rl.envs.perturbations.registry import PERTURBATIONS, make_perturbation, parse_perturbations

__all__ = [
    "Perturbation",
    "PerturbationSet",
    "WidenInitRange",
    "InsertBody",
    "CameraJitter",
    "Lighting",
    "Recolour",
    "SimFault",
    "InjectedSimFault",
    "PERTURBATIONS",
    "make_perturbation",
    "parse_perturbations",
    "rebuild_with_spec_edits",
]
