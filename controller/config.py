"""What the controller is configured with: the controller itself (rate, admittance, wrench
processing, safety limits) and an autonomous run's plan (where and how it polishes)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from controller.admittance import AdmittanceLimits, AdmittanceParams
from controller.safety import SafetyLimits
from controller.wrench import WrenchConfig


class ControllerConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    control_hz: float = Field(default=500.0, ge=125.0, le=1000.0)
    admittance: AdmittanceParams = AdmittanceParams()
    admittance_limits: AdmittanceLimits = AdmittanceLimits()  # what the validator holds it to
    wrench: WrenchConfig = WrenchConfig()
    safety: SafetyLimits = SafetyLimits()
    contact_stiffness_n_per_m: float = Field(
        default=2e4, gt=0.0, description="stiffest surface the cell will touch (for validation)"
    )
    tare_ticks: int = Field(default=50, ge=1, le=10000)

    @property
    def period_s(self) -> float:
        return 1.0 / self.control_hz


class AutonomousPlan(BaseModel):
    """Where and how an autonomous run polishes (world frame)."""

    model_config = ConfigDict(extra="forbid", frozen=True, arbitrary_types_allowed=True)

    start_point_m: tuple[float, float, float]  # on the surface: the demonstrations' first contact
    circle_center_m: tuple[float, float, float]
    radius_m: float = Field(gt=0.0, le=0.5)
    direction: int = Field(default=1, description="+1 counter-clockwise seen from above, −1 not")
    cycles: float = Field(default=5.0, gt=0.0, le=1000.0)
    approach_height_m: float = Field(default=0.02, gt=0.0, le=0.2)
    approach_speed_m_s: float = Field(default=0.05, gt=0.0, le=0.2)
    descent_speed_m_s: float = Field(default=0.02, gt=0.0, le=0.025)
    touch_force_n: float = Field(default=5.0, gt=0.0, le=30.0)
    touchdown_s: float = Field(default=0.05, ge=0.0, le=5.0)
    ramp_s: float = Field(default=0.3, ge=0.0, le=10.0)
    retract_height_m: float = Field(default=0.02, gt=0.0, le=0.2)
    retract_speed_m_s: float = Field(default=0.02, gt=0.0, le=0.1)
    path_stiffness_n_per_m: float = Field(
        default=500.0,
        ge=0.0,
        le=5000.0,
        description="radial spring holding the pad on the circle while polishing (0: none)",
    )
    speed_m_s: float | None = Field(
        default=None, gt=0.0, le=0.5, description="the demonstrations' mean speed along the path"
    )
    speed_gain_n_s_per_m: float = Field(
        default=100.0,
        ge=0.0,
        le=2000.0,
        description="damper toward that speed along the path while polishing (0: none)",
    )
