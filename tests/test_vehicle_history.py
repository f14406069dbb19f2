"""The vehicle's pose history: what the LIDAR and the telemetry read of it, against brute-force references.

The history is a ring of (t, north, east, down, roll, pitch, yaw) rows. ``pose_at`` must give exactly the
floats of the plain algorithm (the whole history in time order, the samples around the asked window,
``np.unwrap`` of their yaw, ``np.interp`` per column, ``rotation_body_to_ned``), however often the ring
wrapped; a single physics step's attitude must equal the vectorised formula a run of steps uses.
"""
import numpy as np
import pytest

from mission.config import VehicleConfig
from sim.vehicle import GRAVITY_M_S2, Vehicle, rotation_body_to_ned

CFG = VehicleConfig()


def reference_pose_at(traj: np.ndarray, times: np.ndarray):
    """The plain algorithm over the (K, 7) trajectory in time order."""
    lo = max(0, int(np.searchsorted(traj[:, 0], times.min(), "right")) - 1)
    hi = int(np.searchsorted(traj[:, 0], times.max(), "left")) + 1
    h = traj[lo:hi]
    cols = [np.interp(times, h[:, 0], h[:, k]) for k in range(1, 6)]
    cols.append(np.interp(times, h[:, 0], np.unwrap(h[:, 6])))
    return np.stack(cols[:3], axis=1), rotation_body_to_ned(cols[3], cols[4], cols[5])


def same_bits(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and np.array_equal(a, b) and np.array_equal(np.signbit(a), np.signbit(b))


def _flight(history: int, steps: int, seed: int):
    """A vehicle flown by random position/velocity/yaw targets (yaw across ±π), stepped one physics step
    at a time; yields after every step with the accelerations and landed flags seen so far."""
    rng = np.random.default_rng(seed)
    veh = Vehicle(CFG, None, [0.0, 0.0, -0.2], yaw_rad=3.0, history=history)
    for k in range(steps):
        if k % 40 == 0:
            if rng.random() < 0.7:
                veh.set_position_target(rng.uniform(-30, 30, 3) * [1, 1, 0.3] + [0, 0, -8],
                                        float(rng.choice([3.1, -3.1, 0.5, 2.9])))
            else:
                veh.set_velocity_target(rng.uniform(-5, 5, 3), float(rng.uniform(-0.8, 0.8)))
        if k == steps // 2:
            veh.set_position_target([0.0, 0.0, 0.0])             # land once on the way
        veh.step(0.02)
        yield veh


@pytest.mark.parametrize("history", [8, 64, 4096])
def test_pose_at_is_the_plain_interpolation_after_the_ring_wraps(history):
    rng = np.random.default_rng(history)
    checked = 0
    for k, veh in enumerate(_flight(history, 900, seed=history)):
        if k % 7:
            continue
        traj = veh.trajectory()
        assert traj.shape == (min(k + 2, history), 7) and (np.diff(traj[:, 0]) > 0).all()
        span = min(0.3, traj[-1, 0] - traj[0, 0])
        for times in (veh.time_s - span + np.sort(rng.uniform(0, span, int(rng.integers(1, 60)))),
                      np.array([veh.time_s - 1e3, veh.time_s + 7.0])):     # outside: the nearest pose
            pos, R = veh.pose_at(times)
            ref_pos, ref_R = reference_pose_at(traj, times)
            assert same_bits(pos, ref_pos) and same_bits(R, ref_R)
            checked += 1
    assert checked > 200


def test_step_attitude_is_the_vectorised_formula_and_kinematics_report_the_state():
    yaw, acc, ground, rows = [], [], [], 0
    veh = None
    for veh in _flight(4096, 600, seed=1):
        s = veh.state
        yaw.append(s.yaw_rad), acc.append(s.accel_ned), ground.append(s.landed)
        kin = veh.kinematics()
        assert kin is veh.kinematics()                          # one snapshot per state
        assert kin == (s.time_s, *s.position_ned.tolist(), *s.velocity_ned.tolist(), s.roll_rad, s.pitch_rad,
                       s.yaw_rad, s.yaw_rate_rad_s)
        rows += 1
    yaw, acc, ground = np.array(yaw), np.array(acc), np.array(ground)
    assert ground.any() and not ground.all()
    cy, sy = np.cos(yaw), np.sin(yaw)                            # the formula of a run of steps (fly_to)
    a_fwd = cy * acc[:, 0] + sy * acc[:, 1]
    a_right = -sy * acc[:, 0] + cy * acc[:, 1]
    up = GRAVITY_M_S2 - acc[:, 2]
    pitch = np.where(ground, 0.0, np.arctan2(-a_fwd, up))
    roll = np.where(ground, 0.0, np.arctan2(a_right, np.hypot(a_fwd, up)))
    traj = veh.trajectory()[-rows:]
    assert same_bits(traj[:, 4], roll) and same_bits(traj[:, 5], pitch)
    assert np.abs(traj[:, 4]).max() > 0.05                       # it did tilt


def test_a_run_of_steps_records_what_single_steps_record():
    """fly_to integrates a straight run in one kernel call and records it at once; stepping the same
    flight one step at a time records the same rows (states, attitudes) bit for bit."""
    a = Vehicle(CFG, None, [0.0, 0.0, -10.0], history=64)
    b = Vehicle(CFG, None, [0.0, 0.0, -10.0], history=64)
    a.fly_to([12.0, -5.0, -14.0], timeout_s=60.0, dt_s=0.02)
    b.set_position_target([12.0, -5.0, -14.0])
    while b.time_s < a.time_s - 1e-9:
        b.step(0.02)
    assert same_bits(a.trajectory(), b.trajectory())
    t = np.linspace(a.time_s - 1.0, a.time_s, 50)
    assert all(same_bits(x, y) for x, y in zip(a.pose_at(t), b.pose_at(t)))
