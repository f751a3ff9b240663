"""The house rules of the layout, checked on the source: dependencies point inward, and importing
the package changes nothing process-wide."""

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _imports(path: Path) -> set[str]:
    """Every module name ``path`` imports, at any depth (lazy imports inside functions included)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def _offenders(folder: str, forbidden: tuple[str, ...]) -> dict[str, list[str]]:
    out = {}
    for f in sorted((ROOT / folder).rglob("*.py")):
        bad = sorted(n for n in _imports(f) if any(n == p or n.startswith(p + ".") for p in forbidden))
        if bad:
            out[str(f.relative_to(ROOT))] = bad
    return out


@pytest.mark.parametrize(
    "folder, forbidden",
    [
        ("jopat_rl", ("recipes", "benchmarks", "tests")),  # the package never imports recipes
        ("jopat_rl/modules", ("jopat_rl.envs", "jopat_rl.data", "jopat_rl.evaluation")),  # the model never imports envs
        ("jopat_rl/objectives", ("jopat_rl.envs", "jopat_rl.data", "jopat_rl.evaluation")),
        ("jopat_rl/tracks", ("jopat_rl.data", "jopat_rl.envs")),  # no data <-> tracks cycle
    ],
)
def test_dependencies_point_inward(folder, forbidden):
    assert _offenders(folder, forbidden) == {}


def _uses_sys_path(path: Path) -> bool:
    return any(isinstance(n, ast.Attribute) and n.attr == "path" and isinstance(n.value, ast.Name)
               and n.value.id == "sys" for n in ast.walk(ast.parse(path.read_text())))


def test_recipes_do_not_edit_sys_path():
    """Recipes run as modules (``python -m recipes.<name>.main``); none touches ``sys.path``."""
    assert [str(f.relative_to(ROOT)) for f in (ROOT / "recipes").rglob("*.py") if _uses_sys_path(f)] == []


def test_importing_the_package_sets_no_rendering_backend():
    """MUJOCO_GL is defaulted when an env is built, never at import; matplotlib's backend is never switched."""
    code = (
        "import os, importlib, pkgutil, jopat_rl\n"
        "for m in pkgutil.walk_packages(jopat_rl.__path__, 'jopat_rl.'):\n"
        "    if 'libero' in m.name or 'so101' in m.name or 'cotracker' in m.name:\n"
        "        continue\n"
        "    importlib.import_module(m.name)\n"
        "import sys\n"
        "print(os.environ.get('MUJOCO_GL'), 'matplotlib.pyplot' in sys.modules)\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.strip().splitlines()[-1] == "None False"
