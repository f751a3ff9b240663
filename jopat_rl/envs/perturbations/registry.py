"""The catalogue names (package docstring) and how a spec string or list becomes perturbation objects."""
from __future__ import annotations

from typing import Any, Sequence

from jopat_rl.envs.perturbations.base import Perturbation
from jopat_rl.envs.perturbations.bodies import InsertBody
from jopat_rl.envs.perturbations.camera import CameraJitter
from jopat_rl.envs.perturbations.faults import SimFault
from jopat_rl.envs.perturbations.init_range import WidenInitRange
from jopat_rl.envs.perturbations.lighting import Lighting
from jopat_rl.envs.perturbations.recolour import Recolour

__all__ = ["PERTURBATIONS", "make_perturbation", "parse_perturbations"]

PERTURBATIONS: dict[str, Any] = {
    "widen_init": WidenInitRange,
    "occluder": lambda **kw: InsertBody(**{"name": "occluder", "kind": "occluder", **kw}),
    "distractor": lambda **kw: InsertBody(**{"name": "distractor", "kind": "distractor", "shape": "cylinder",
                                             "size": (0.025, 0.04), "rgba": None, **kw}),
    "camera_jitter": CameraJitter,
    "lighting": Lighting,
    "recolour": Recolour,
    "fault": SimFault,
}


def make_perturbation(name: str, **kwargs) -> Perturbation:
    """Build a perturbation by catalogue name (see the package docstring), e.g. ``("occluder", fraction=0.3)``."""
    if name not in PERTURBATIONS:
        raise ValueError(f"unknown perturbation {name!r}; known: {sorted(PERTURBATIONS)}")
    return PERTURBATIONS[name](**kwargs)


def parse_perturbations(spec: str | Sequence | None) -> list[Perturbation]:
    """``"occluder+camera_jitter"``, ``["lighting", {"name": "widen_init", "margin": 0.1}]``, ``None``/"none" -> list."""
    if spec is None:
        return []
    if isinstance(spec, str):
        spec = [s for s in spec.replace(",", "+").split("+") if s.strip() and s.strip() != "none"]
    out = []
    for item in spec:
        if isinstance(item, Perturbation):
            out.append(item)
        elif isinstance(item, str):
            out.append(make_perturbation(item.strip()))
        elif isinstance(item, dict):
            kw = dict(item)
            out.append(make_perturbation(kw.pop("name"), **kw))
        else:
            raise TypeError(f"perturbation spec items must be names, dicts or Perturbation objects, got {item!r}")
    return out
