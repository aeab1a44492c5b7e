"""MuJoCo (robosuite) tasks, scripted experts, a teleop-like recorder, perturbations and the closed-loop evaluator."""
import os as _os

# headless rendering: the one place MUJOCO_GL gets its default; it must be set before mujoco
# is imported, and every module that renders (workers included) imports this package first
_os.environ.setdefault("MUJOCO_GL", "egl")
