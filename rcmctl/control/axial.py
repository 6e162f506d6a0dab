"""Depth-domain axial regulation (paper Sec. III-C, Eq. depth_domain_regulation):

    lambda_target_t = clip(lambda_target_{t-1} + k_d e_d, lambda_min, lambda_max),
    e_d = d_op - d_set   (normalised relative depth; larger = the view is too far).

Sign: lambda is where the trocar sits on the shaft (0 at the shaft base, 1 at the optical
centre), so deeper insertion = smaller lambda. A view that is too far (e_d > 0) must move
the camera toward the tissue, i.e. insert deeper, i.e. decrease lambda: k_d < 0.
"""

from __future__ import annotations

import numpy as np

from rcmctl import _validate
from rcmctl.errors import InvalidValue


class AxialRegulator:
    """Streaming lambda_target from depth errors.

    Args:
        lambda_min, lambda_max: insertion range (deepest, shallowest).
        k_d: gain per update in lambda units per unit of e_d; must be < 0 (see module doc).
        lambda_target: initial target (e.g. the current lambda).
        deadband: |e_d| below this leaves the target unchanged.
    """

    def __init__(
        self,
        lambda_min: float,
        lambda_max: float,
        k_d: float = -0.02,
        lambda_target: float | None = None,
        deadband: float = 0.0,
    ):
        lo, hi = _validate.interval("lambda_min", lambda_min, "lambda_max", lambda_max)
        k_d = _validate.scalar("k_d", k_d)
        if k_d >= 0:
            raise InvalidValue(
                f"k_d must be < 0, got {k_d}: deeper insertion is smaller lambda, so a view "
                "that is too far (e_d > 0) must decrease lambda"
            )
        deadband = _validate.scalar("deadband", deadband)
        if deadband < 0:
            raise InvalidValue(f"deadband must be >= 0, got {deadband}")
        self.lambda_min, self.lambda_max, self.k_d, self.deadband = lo, hi, k_d, deadband
        self._initial = 0.5 * (lo + hi) if lambda_target is None else float(lambda_target)
        self.lambda_target = self._clip(_validate.scalar("lambda_target", self._initial))

    def _clip(self, lam: float) -> float:
        return float(np.clip(lam, self.lambda_min, self.lambda_max))

    def reset(self, lambda_target: float) -> None:
        """Restart from `lambda_target` (clipped to the range)."""
        self.lambda_target = self._clip(_validate.scalar("lambda_target", lambda_target))

    def update(self, depth_error: float) -> float:
        """One regulation step with e_d = d_op - d_set; returns the new lambda_target."""
        e_d = _validate.scalar("depth_error", depth_error)
        if abs(e_d) > self.deadband:
            self.lambda_target = self._clip(self.lambda_target + self.k_d * e_d)
        return self.lambda_target
