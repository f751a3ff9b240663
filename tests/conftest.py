import os
import sys

# Headless MuJoCo rendering on the CPU (Mesa); set before mujoco is imported.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
sys.path.insert(0, os.path.dirname(__file__))
