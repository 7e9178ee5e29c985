"""Timing stage: GeometricPath (+ RobotPath) -> time-optimal TimeLaw with toppra."""

from __future__ import annotations

import logging
from dataclasses import dataclass

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class TimingLimits:
    """Kinematic tray bounds (None disables one): |r'| sd, |r''|, |theta-dot|, |theta-ddot|."""

    tray_velocity_m_s: float | None = None
    tray_acceleration_m_s2: float | None = None
    yaw_rate_rad_s: float | None = None
    yaw_acceleration_rad_s2: float | None = None
