"""Settings of the initial-configuration search (numpy only: no CasADi on import)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rcmctl import _validate
from rcmctl.errors import InvalidValue


@dataclass(frozen=True)
class InitConfig:
    """Settings of the initial-configuration search (defaults: see docs/theory.md)."""

    w_kappa: float = 0.05  # weight of kappa in the score
    w_m: float = 1.0  # weight of the joint-limit margin in the score
    grid: int = 9  # seeds per null-space direction (grid x grid for nv >= 7)
    radius: float = 2.0  # r: alpha, beta in [-r, r] [rad]; reaches the panda/xarm7 optimum
    sigma_tol: float = 1e-9  # sigma_min+ below this counts as zero (a singular pose)
    projection_tol: float = 1e-10  # ||e_ini|| accepted after projection
    projection_iters: int = 50  # cap on projection iterations per seed
    rcm_tol: float = 1e-3  # [m] trocar-to-shaft distance accepted at q0
    ipopt_max_iter: int = 200
    ipopt_tol: float = 1e-10

    def __post_init__(self) -> None:
        _validate.integer("grid", self.grid, 1)
        _validate.integer("projection_iters", self.projection_iters, 1)
        _validate.integer("ipopt_max_iter", self.ipopt_max_iter, 0)
        for name in ("w_kappa", "w_m"):
            if not np.isfinite(getattr(self, name)):
                raise InvalidValue(f"{name} must be finite, got {getattr(self, name)}")
        if not (np.isfinite(self.radius) and self.radius > 0):
            raise InvalidValue(f"radius must be > 0 [rad], got {self.radius}")
        for name in ("sigma_tol", "projection_tol", "rcm_tol", "ipopt_tol"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise InvalidValue(f"{name} must be > 0, got {getattr(self, name)}")
