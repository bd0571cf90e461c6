"""How strongly a model's output follows the reaction it is fed: α and β, and activation checks.

α = ∂F̂_h,n/∂F_env,n: in closed loop the pressing force settles where F_env,n = F̂_h,n(F_env,n, …),
so bias and a person's push are amplified by 1/(1 − α). β = ∂F̂_h,t/∂v_t along the direction of
motion: a model with β near the admittance damping b_t cancels it. Both are the 95th percentile over
the training contact samples.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from models.features import FeatureSet

ALPHA_WARN = 0.5
ALPHA_REFUSE = 0.9
BETA_REFUSE_FRACTION_OF_B_T = 0.8


def feeds_back(fs: FeatureSet) -> bool:
    """Whether a feature set takes in anything the closed loop feeds back (the reaction F_env, μ,
    the velocity, the depth): only then do α and β mean anything."""
    return fs is FeatureSet.THESIS


def alpha_beta(
    model_jacobian: np.ndarray,
    x: np.ndarray,
    fs: FeatureSet,
    percentile: float = 95.0,
    stiffness_n_per_m: np.ndarray | None = None,
) -> tuple[float, float]:
    """α and β from the input Jacobian (n, 3, n_in) at the training inputs x (n, n_in).

    With the contact stiffness under each sample, α also counts the path through the depth: the
    pad sinks F_env,n / k into the surface, and rel_z is an input of the thesis set."""
    j = model_jacobian
    if not feeds_back(fs):
        return 0.0, 0.0  # neither F_env, μ nor the velocity among the inputs: nothing to copy
    # β: along the direction of motion in the surface plane.
    v = x[:, 3:5]
    speed = np.hypot(v[:, 0], v[:, 1])
    moving = speed > 0.01
    if moving.any():
        u = v[moving] / speed[moving, None]
        jt = j[moving][:, 0:2, 3:5]  # ∂F̂_h,xy / ∂v_xy
        beta_s = np.einsum("ni,nij,nj->n", u, jt, u)
        beta = float(np.percentile(beta_s, percentile))
    else:
        beta = 0.0
    # α: F̂_h,n = −F̂_h,z and F_env,n = −F_env,z, so ∂F̂_h,n/∂F_env,n = ∂F̂_h,z/∂F_env,z, plus the
    # path through μ = |F_env,t| / F_env,n (∂μ/∂F_env,n = −μ/F_env,n).
    fn = -x[:, 8]
    mu = x[:, 9]
    ok = fn > 1e-3
    d_fz = j[ok, 2, 8]
    d_mu = j[ok, 2, 9]
    # ∂F̂_h,n/∂F_env,n = (−∂F̂_h,z/∂F_env,z · −1) + (−∂F̂_h,z/∂μ) · (−μ/F_n)
    alpha_s = d_fz + d_mu * mu[ok] / fn[ok]
    if stiffness_n_per_m is not None:
        # depth = −rel_z = F_env,n / k, so ∂F̂_h,n/∂F_env,n gains (−∂F̂_h,z/∂(−rel_z)) / k.
        alpha_s = alpha_s + j[ok, 2, 2] / np.asarray(stiffness_n_per_m, dtype=float)[ok]
    alpha = float(np.percentile(alpha_s, percentile)) if alpha_s.size else 0.0
    return alpha, beta


@dataclass(frozen=True)
class Activation:
    allowed: bool
    reason: str = ""
    warnings: list[str] = field(default_factory=list)


def check_activation(
    *,
    alpha: float,
    beta: float,
    trained_controller: dict,
    trained_payload_kg: float,
    controller: dict,
    payload_kg: float,
) -> Activation:
    """May this model drive the robot under the given admittance parameters and payload?"""
    warnings: list[str] = []
    if trained_controller != controller:
        return Activation(
            False,
            f"the model was trained under admittance {trained_controller}; the controller now has "
            f"{controller}",
        )
    if abs(trained_payload_kg - payload_kg) > 1e-6:
        return Activation(
            False,
            f"the model was trained with a {trained_payload_kg:g} kg payload; the tool now has "
            f"{payload_kg:g} kg",
        )
    if alpha >= ALPHA_REFUSE:
        return Activation(
            False,
            f"α = {alpha:.2f} ≥ {ALPHA_REFUSE}: the model copies the reaction force; in closed "
            f"loop a bias or a push would be amplified {1 / max(1 - alpha, 1e-3):.0f}×",
        )
    b_t = float(min(controller["damping_n_s_per_m"][:2]))
    if beta >= BETA_REFUSE_FRACTION_OF_B_T * b_t:
        return Activation(
            False,
            f"β = {beta:.1f} N·s/m ≥ {BETA_REFUSE_FRACTION_OF_B_T} × b_t = "
            f"{BETA_REFUSE_FRACTION_OF_B_T * b_t:.1f}: the model would cancel the admittance "
            "damping along the surface",
        )
    if alpha > ALPHA_WARN:
        warnings.append(
            f"α = {alpha:.2f} > {ALPHA_WARN}: bias and pushes are amplified "
            f"{1 / (1 - alpha):.1f}× in closed loop"
        )
    return Activation(True, "", warnings)
