"""What the initial-configuration search returns: metrics, candidates and the result."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from rcmctl.initconf.config import InitConfig


@dataclass(frozen=True)
class Metrics:
    """The score and its parts at one configuration."""

    score: float
    sigma_min: float  # sigma_min+ of J_rot
    kappa: float  # sigma_max / sigma_min+
    margin: float  # m(q)
    e_ini: float  # ||e_ini(q)||
    singular_values: tuple[float, ...]  # of J_rot, descending


@dataclass(frozen=True)
class Candidate:
    """A configuration with its metrics and its (alpha, beta) null-space coordinates."""

    angles: tuple[float, ...]  # one value per joint [rad or m]
    metrics: Metrics
    alpha: float
    beta: float


@dataclass
class InitResult:
    """Result of `solve_initial_configuration`."""

    joint_names: list[str]
    q0: Candidate
    best_seed: Candidate
    q_star: Candidate
    lambda_trocar: float  # lambda of the trocar on the shaft (constant on e_ini = 0)
    insertion_depth: float  # [m]
    solver_status: str  # IPOPT's return status
    solver_success: bool
    used: str  # "ipopt" or "best_seed" (IPOPT failed or did not improve)
    iterations: int
    seeds_total: int
    seeds_failed: int  # projections that did not reach projection_tol within the cap
    timings: dict[str, float]  # [s] per phase
    grid_alpha: list[float]
    grid_beta: list[float]
    grid_score: list[list[float | None]]  # score of each projected seed, None if it failed
    config: InitConfig = field(default_factory=InitConfig)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
