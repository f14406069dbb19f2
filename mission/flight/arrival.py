"""When a step's target counts as reached: at rest on it, or hovering near it for a while.

The training env scans once the vehicle is within ``fly.arrive_tolerance_m`` of its target, slower than
``arrive_speed_m_s`` and with roll and pitch under ``arrive_tilt_deg`` (the *at rest* test; the bundled
simulator's vehicle passes it within 0.3 s of coming near). A real autopilot's hover is looser: PX4 v1.18's
SIH quadrotor wanders 0.2-0.8 m around a held setpoint at 0.2-0.6 m/s with a 1-3° lean (measured,
docs/real-autopilot.md), so the at-rest test may not hold for tens of seconds and each step would wait
``fly.move_timeout_s``. The *hovering* test also accepts a vehicle whose every sample of the last
``fly.arrive_hover_window_s`` lies within ``arrive_hover_m`` of the target, below ``arrive_hover_speed_m_s``
and ``arrive_hover_tilt_deg``: it is holding the target as well as that autopilot holds anything. Each
return of the scan is registered with its own pose (motion de-skew) either way.
"""
from __future__ import annotations

import numpy as np

from mission.lidar.pose_buffer import PoseBuffer


def at_rest_on(target_ned: np.ndarray, position_ned: np.ndarray, velocity_ned: np.ndarray, rpy_rad: np.ndarray,
               tolerance_m: float, speed_m_s: float, tilt_rad: float) -> bool:
    """One sample: distance (m), speed (m/s), |roll| and |pitch| (rad) all under their limits."""
    return bool(np.linalg.norm(np.asarray(position_ned) - target_ned) < tolerance_m
                and np.linalg.norm(velocity_ned) < speed_m_s and np.all(np.abs(np.asarray(rpy_rad)[:2]) < tilt_rad))


def hovering_near(target_ned: np.ndarray, poses: PoseBuffer, window_s: float, near_m: float, speed_m_s: float,
                  tilt_rad: float) -> bool:
    """Every sample of the last ``window_s`` seconds of ``poses`` within ``near_m`` of the target, slower than
    ``speed_m_s``, with |roll| and |pitch| under ``tilt_rad``; the window must be covered (samples spanning
    at least 90 % of it, 5 or more of each kind). ``window_s`` 0 turns the test off."""
    if window_s <= 0:
        return False
    pt, pos, vel, at, rpy = poses.recent(window_s)
    if len(pt) < 5 or len(at) < 5 or pt[-1] - pt[0] < 0.9 * window_s or at[-1] - at[0] < 0.9 * window_s:
        return False
    return bool(np.all(np.linalg.norm(pos - target_ned, axis=1) < near_m)
                and np.all(np.linalg.norm(vel, axis=1) < speed_m_s) and np.all(np.abs(rpy[:, :2]) < tilt_rad))
