"""`import mujoco` with its failure modes turned into typed errors.

MuJoCo loads the OpenGL backend named by MUJOCO_GL when it is imported, so a
misconfigured backend breaks even simulations that never render.
"""

from __future__ import annotations

import os

from rcmctl.errors import SimError

try:
    import mujoco
except ImportError as exc:
    raise SimError(f"MuJoCo is not installed ({exc}): pip install 'rcmctl[sim]'") from exc
except (RuntimeError, AttributeError, OSError) as exc:
    raise SimError(
        f"MuJoCo cannot load its OpenGL backend MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}: "
        f"{exc}; use MUJOCO_GL=egl for offscreen rendering, or unset MUJOCO_GL when not "
        "rendering"
    ) from exc

__all__ = ["mujoco"]
