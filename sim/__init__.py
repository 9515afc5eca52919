"""MuJoCo stand-in for the AUBO-i5 unplug-transfer-insert cell.

Importing any ``mpreg.sim`` module sets ``MUJOCO_GL=egl`` unless it is already set (headless
rendering; set ``MUJOCO_GL=osmesa`` yourself where EGL is unavailable).
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
