import os

# Headless rendering; MuJoCo fixes its GL backend at first import, so set it before any test imports mujoco.
os.environ.setdefault("MUJOCO_GL", "egl")
