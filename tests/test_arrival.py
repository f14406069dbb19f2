"""mission.flight.arrival: the at-rest test of the training env, and the hovering test that lets a real
autopilot's looser hold (PX4 SIH: 0.2-0.8 m wander at 0.2-0.6 m/s, 1-3° lean) arrive."""
import numpy as np
import pytest

from mission.flight.arrival import at_rest_on, hovering_near
from mission.lidar.pose_buffer import PoseBuffer

TARGET = np.array([10.0, -5.0, -20.0])
AT_REST = (0.2, 0.3, np.radians(1.5))          # the defaults: fly.arrive_tolerance_m, arrive_speed_m_s, arrive_tilt_deg
HOVER = (2.0, 1.0, 1.0, np.radians(6.0))       # arrive_hover_window_s, arrive_hover_m, _speed_m_s, _tilt_deg


def hover(seconds=3.0, offset=(0.0, 0.0, 0.0), drift_m_s=0.0, amplitude_m=0.5, lean_deg=2.0, rock_deg=2.0):
    """A PoseBuffer of a vehicle wandering ``amplitude_m`` around TARGET + offset (period 6 s: up to 0.5 m/s;
    plus ``drift_m_s`` north), leaning ``lean_deg`` and rocking ±``rock_deg``; positions 30 Hz, attitude 50 Hz."""
    buf = PoseBuffer(10.0)
    w = 2 * np.pi / 6.0
    for t in np.arange(0.0, seconds, 1 / 30):
        wander = amplitude_m * np.array([np.sin(w * t + 1.0), np.cos(0.8 * w * t), 0.3 * np.sin(1.7 * w * t)])
        vel = amplitude_m * w * np.array([np.cos(w * t + 1.0), -0.8 * np.sin(0.8 * w * t), 0.51 * np.cos(1.7 * w * t)])
        buf.add_position(t, TARGET + offset + [drift_m_s * t, 0, 0] + wander, vel + [drift_m_s, 0, 0])
    for t in np.arange(0.0, seconds, 1 / 50):
        buf.add_attitude(t, np.radians(lean_deg + rock_deg * np.sin(5 * t)), np.radians(rock_deg * np.cos(5 * t)), 0.3)
    return buf


def test_a_vehicle_at_rest_on_its_target_arrives():
    assert at_rest_on(TARGET, TARGET + [0.1, 0, 0], np.zeros(3), np.radians([1.0, -1.0, 40.0]), *AT_REST)
    assert not at_rest_on(TARGET, TARGET + [0.25, 0, 0], np.zeros(3), np.zeros(3), *AT_REST)       # too far
    assert not at_rest_on(TARGET, TARGET, [0.0, 0.31, 0.0], np.zeros(3), *AT_REST)                 # too fast
    assert not at_rest_on(TARGET, TARGET, np.zeros(3), np.radians([0.0, 1.6, 0.0]), *AT_REST)      # tilted


def test_a_loose_hover_on_the_target_is_never_at_rest_but_hovers_near():
    buf = hover()
    _, pos, vel, _, rpy = buf.recent(2.0)
    assert not any(at_rest_on(TARGET, p, v, r, *AT_REST) for p, v, r in zip(pos, vel, rpy))   # never, in 2 s
    assert hovering_near(TARGET, buf, *HOVER)
    assert not hovering_near(TARGET, buf, 0.0, *HOVER[1:])                # window 0: the at-rest test only


@pytest.mark.parametrize("case", [dict(drift_m_s=1.5, offset=(-3.0, 0.0, 0.0)), dict(offset=(0.0, 0.8, 0.0)),
                                  dict(lean_deg=5.0), dict(seconds=1.5)],
                         ids=["flying through it", "beside it", "leaning", "too little telemetry"])
def test_the_hovering_test_refuses_what_is_not_holding_the_target(case):
    assert not hovering_near(TARGET, hover(**case), *HOVER)
