"""Validation of recipe configs (Hydra / OmegaConf) *before* any long work starts.

Every recipe's ``main.py`` calls its ``utils.validate(cfg)`` first; the checks here turn a
missing (``???``) or wrong value, or a path that does not exist, into one
:class:`RecipeConfigError` that lists every problem with the key and the expected value, e.g.::

    config error in recipes/finetune/config.yaml:
      - init_from: '/no/such.pt' does not exist (a checkpoint from recipes/pretrain)
      - train.steps: expected an integer >= 1, got -5
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

__all__ = ["RecipeConfigError", "Checker"]


class RecipeConfigError(ValueError):
    pass


_MISSING = object()


class Checker:
    """Collects problems; :meth:`raise_if_any` raises them all at once."""

    def __init__(self, cfg, where: str):
        self.cfg, self.where, self.problems = cfg, where, []

    def get(self, key: str, default=_MISSING):
        from omegaconf import OmegaConf

        node = self.cfg
        parts = key.split(".")
        for p in parts:
            if OmegaConf.is_dict(node) and p in node.keys() and OmegaConf.is_missing(node, p):
                self.problems.append(f"{key}: is required (???); pass {key}=...")
                return None
            if node is None or p not in node:
                if default is not _MISSING:
                    return default
                self.problems.append(f"{key}: missing (add it to the config or pass +{key}=...; Hydra needs the + "
                                     f"for a key the config does not have)")
                return None
            node = node[p]
        return node

    def add(self, msg: str) -> None:
        self.problems.append(msg)

    def integer(self, key: str, minimum: int | None = None, maximum: int | None = None):
        v = self.get(key)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, int) or (minimum is not None and v < minimum) or \
                (maximum is not None and v > maximum):
            rng = f" >= {minimum}" if minimum is not None else ""
            rng += f" and <= {maximum}" if maximum is not None else ""
            self.problems.append(f"{key}: expected an integer{rng}, got {v!r}")
            return None
        return v

    def number(self, key: str, minimum: float | None = None, maximum: float | None = None, strict_min: bool = False):
        v = self.get(key)
        if v is None:
            return None
        ok = isinstance(v, (int, float)) and not isinstance(v, bool)
        if ok and minimum is not None:
            ok = v > minimum if strict_min else v >= minimum
        if ok and maximum is not None:
            ok = v <= maximum
        if not ok:
            lo = "" if minimum is None else (f" > {minimum}" if strict_min else f" >= {minimum}")
            hi = "" if maximum is None else f" <= {maximum}"
            self.problems.append(f"{key}: expected a number{lo}{hi}, got {v!r}")
            return None
        return v

    def choice(self, key: str, choices: Iterable):
        v = self.get(key)
        choices = tuple(choices)
        if v is not None and v not in choices:
            self.problems.append(f"{key}: expected one of {list(choices)}, got {v!r}")
            return None
        return v

    def path(self, key: str, kind: str = "file", hint: str = "", required: bool = True):
        """``key`` as a ``Path``; ``kind``: ``"file"``, ``"dir"`` or ``"file_or_dir"`` (a checkpoint file or a
        ``save_pretrained`` directory)."""
        v = self.get(key) if required else self.get(key, None)
        if v in (None, ""):
            if required and v == "":
                self.problems.append(f"{key}: is empty; expected a {kind.replace('_', ' ')} path{hint}")
            return None
        p = Path(str(v)).expanduser()
        if kind == "file" and not p.is_file():
            self.problems.append(f"{key}: {str(v)!r} does not exist or is not a file{hint}")
        elif kind == "dir" and not p.is_dir():
            self.problems.append(f"{key}: {str(v)!r} does not exist or is not a directory{hint}")
        elif kind == "file_or_dir" and not (p.is_file() or p.is_dir()):  # a checkpoint file or a model directory
            self.problems.append(f"{key}: {str(v)!r} does not exist or is not a file or a directory{hint}")
        return p

    def device(self, key: str = "device"):
        """``auto`` (default when absent), ``cpu``, ``cuda`` or ``cuda:N``, resolved in this process
        (:func:`jopat_rl.devices.resolve_device`): an unknown value, or CUDA where there is none, is refused."""
        from jopat_rl.devices import resolve_device

        v = self.get(key, "auto")
        try:
            return resolve_device(v, key=key)
        except ValueError as err:
            self.problems.append(str(err))
            return None

    def metaworld_tasks(self, key: str, allow_empty: bool = True):
        v = self.get(key)
        if v is None:
            return None
        tasks = [v] if isinstance(v, str) else list(v)
        if not tasks and not allow_empty:
            self.problems.append(f"{key}: expected at least one Meta-World task")
        try:
            from metaworld.policies import ENV_POLICY_MAP
        except ImportError:
            self.problems.append(f"{key}: the metaworld package is not installed (pip install 'jopat-rl[metaworld]')")
            return tasks
        unknown = [t for t in tasks if t not in ENV_POLICY_MAP]
        if unknown:
            self.problems.append(f"{key}: unknown Meta-World task(s) {unknown} (no scripted expert); e.g. "
                                 f"'button-press-topdown-v3', 'reach-v3', 'push-v3'")
        return tasks

    def raise_if_any(self) -> None:
        if self.problems:
            raise RecipeConfigError(f"config error in {self.where}:\n  - " + "\n  - ".join(self.problems))
