"""The simulated bag world (MuJoCo 4): bags, deformations, head camera, manual-deformation videos.

Importing this package selects MuJoCo's EGL backend (headless offscreen rendering) unless
``MUJOCO_GL`` is already set; it must happen before ``mujoco`` is first imported.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
