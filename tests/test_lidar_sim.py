"""sim.lidar: a scan of a box room (real World, open3d/Embree) against analytic geometry; skew, noise, errors."""
import math

import numpy as np
import pytest

from mission.config import LidarConfig
from mission.lidar.models import beam_directions, beam_origins, mount_transform
from sim.lidar import LidarError, LidarSim, constant_velocity_pose, static_pose
from sim.vehicle import rotation_body_to_ned
from sim.world import World

from room import ROOM_HI, ROOM_LO, SENSOR, room_scene


@pytest.fixture(scope="module")
def room():
    w = World(room_scene())
    yield w
    w.close()


def room_range(o, d, lo=ROOM_LO, hi=ROOM_HI):
    """(N,) exact distance along unit d from o (inside the room) to the first wall."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d > 0, (hi - o) / d, np.where(d < 0, (lo - o) / d, np.inf))
    return t.min(axis=1)


def wall_distance(p, lo=ROOM_LO, hi=ROOM_HI):
    """(N,) distance of points to the nearest wall plane (0 on the room's surface)."""
    return np.minimum(np.abs(p - lo), np.abs(p - hi)).min(axis=1)


def expected_rays(sim, scan, pos, R_b2n):
    """Reference: emitter and direction in NED of each ray from the pattern and the pose at its time."""
    pat = sim.pattern
    c = scan.channel.astype(int)
    az = scan.azimuth_rad + pat.azimuth_offsets_rad[c]
    R_s2b, off = mount_transform(sim.cfg)
    R = np.broadcast_to(R_b2n, (len(scan), 3, 3)) @ R_s2b          # sensor -> NED at each ray's time
    d = np.einsum("nij,nj->ni", R, beam_directions(pat.elevations_rad[c], az))
    o = np.broadcast_to(pos, (len(scan), 3)) + np.einsum("nij,nj->ni", R, beam_origins(pat.vertical_offsets_m[c]))
    o = o + np.einsum("nij,j->ni", np.broadcast_to(R_b2n, (len(scan), 3, 3)), off)
    return o, d


def test_static_scan_matches_analytic_room(room):
    cfg = LidarConfig(model="vlp16")
    sim = LidarSim(cfg, room, seed=0)
    s = sim.scan(static_pose(SENSOR), t0_s=2.0)
    assert len(s) == 28800 and s.valid.all()
    assert s.points().shape == (28800, 3)
    # timing: one rotation from t0, firing order, the scan starts at azimuth 0 (t0 is a rotation boundary)
    assert s.time_s[0] == pytest.approx(2.0) and np.all(np.diff(s.time_s) > 0)
    assert s.time_s[-1] - s.time_s[0] < 0.1
    assert s.azimuth_rad[0] == pytest.approx(0.0, abs=1e-12)
    assert np.array_equal(s.channel[:32], np.tile(np.arange(16), 2))
    o, d = expected_rays(sim, s, SENSOR, np.eye(3))
    r = room_range(o, d)
    assert np.allclose(s.range_m, r, atol=2e-5 * r.max())
    assert np.allclose(s.points_ned, o + r[:, None] * d, atol=1e-3)
    assert wall_distance(s.points_ned).max() < 1e-3


def test_tilted_mount_and_attitude(room):
    cfg = LidarConfig(model="vlp32c", mount_rpy_deg=(5.0, -60.0, 20.0), mount_offset_m=(0.2, 0.0, 0.1),
                      azimuth_resolution_deg=1.0)
    sim = LidarSim(cfg, room, seed=0)
    R = rotation_body_to_ned(np.array([0.1]), np.array([-0.05]), np.array([1.2]))[0]
    s = sim.scan(static_pose(SENSOR, R), t0_s=0.33)
    o, d = expected_rays(sim, s, SENSOR, R)
    r = room_range(o, d)
    assert np.allclose(s.range_m, r, atol=1e-3)
    assert wall_distance(s.points()).max() < 1e-3
    assert s.time_s[0] >= 0.33


def test_moving_sensor_gives_a_skewed_scan_on_the_true_surface(room):
    cfg = LidarConfig(model="vlp16", azimuth_resolution_deg=0.576)
    sim = LidarSim(cfg, room, seed=0)
    v = np.array([5.0, -3.0, 1.0])                      # 6 m/s: 0.6 m over one rotation
    t0 = 7.0
    s = sim.scan(constant_velocity_pose(SENSOR, v, t0), t0_s=t0)
    pos_i = SENSOR + (s.time_s - t0)[:, None] * v
    o, d = expected_rays(sim, s, pos_i, np.eye(3))
    assert np.allclose(s.range_m, room_range(o, d), atol=1e-3)
    assert wall_distance(s.points()).max() < 1e-3      # every point on the real wall: cast from its own time
    # registered with the pose at t0 instead (no de-skew), the late points float off the walls
    wrong = SENSOR + (o - pos_i) + s.range_m[:, None] * d
    late = s.time_s > t0 + 0.08
    assert np.median(wall_distance(wrong[late])) > 0.3


def test_noise_and_dropout_statistics(room):
    cfg = LidarConfig(model="vlp16", range_noise_m=0.05, dropout=0.3)
    a = LidarSim(cfg, room, seed=11).scan(static_pose(SENSOR), 1.0)
    b = LidarSim(cfg, room, seed=11).scan(static_pose(SENSOR), 1.0)
    c = LidarSim(cfg, room, seed=12).scan(static_pose(SENSOR), 1.0)
    assert np.array_equal(a.range_m, b.range_m, equal_nan=True)
    assert not np.array_equal(a.range_m, c.range_m, equal_nan=True)
    n = len(a)
    lost = 1.0 - a.valid.mean()
    assert abs(lost - 0.3) < 4 * math.sqrt(0.3 * 0.7 / n)
    exact = LidarSim(LidarConfig(model="vlp16"), room, seed=0).scan(static_pose(SENSOR), 1.0).range_m
    err = (a.range_m - exact)[a.valid].astype(np.float64)
    assert abs(err.mean()) < 4 * 0.05 / math.sqrt(err.size)
    assert abs(err.std() / 0.05 - 1.0) < 0.03
    # points follow the noisy range along the ray
    o, d = expected_rays(LidarSim(cfg, room, 0), a, SENSOR, np.eye(3))
    assert np.allclose(a.points(), (o + a.range_m[:, None].astype(np.float64) * d)[a.valid], atol=1e-5)


def test_min_max_range_and_intensity(room):
    cfg = LidarConfig(model="vlp16", min_range_m=9.0, max_range_m=20.0, reflectivity=200)
    sim = LidarSim(cfg, room, seed=0)
    s = sim.scan(static_pose(SENSOR), 0.0)
    o, d = expected_rays(sim, s, SENSOR, np.eye(3))
    r = room_range(o, d)
    inside = (r >= 9.0 + 1e-3) & (r <= 20.0 - 1e-3)
    outside = (r < 9.0 - 1e-3) | (r > 20.0 + 1e-3)
    assert s.valid[inside].all() and not s.valid[outside].any()
    assert np.isnan(s.points_ned[outside]).all() and (s.intensity[outside] == 0).all()
    # reflectivity · |cos(incidence)|: a wall's normal is the axis of the plane the point lies on
    p = s.points_ned[s.valid]
    axis = np.minimum(np.abs(p - ROOM_LO), np.abs(p - ROOM_HI)).argmin(axis=1)
    expect = np.rint(200 * np.abs(d[s.valid][np.arange(len(p)), axis]))
    assert np.abs(s.intensity[s.valid].astype(int) - expect).max() <= 1    # float32 normals may tip a .5
    assert len(np.unique(s.intensity[s.valid])) > 20


def test_bad_input_is_a_clear_error(room):
    sim = LidarSim(LidarConfig(), room, seed=0)
    with pytest.raises(LidarError, match="non-finite"):
        sim.scan(static_pose([np.nan, 0.0, 0.0]), 0.0)
    with pytest.raises(LidarError, match="non-finite"):
        sim.scan(lambda t: (np.zeros((len(t), 3)), np.full((len(t), 3, 3), np.nan)), 0.0)
    with pytest.raises(LidarError, match="shapes"):
        sim.scan(lambda t: (np.zeros((2, 3)), np.eye(3)), 0.0)
    with pytest.raises(LidarError, match="t0_s"):
        sim.scan(static_pose(SENSOR), float("nan"))
    cfg = LidarConfig()
    cfg.max_range_m = cfg.min_range_m
    with pytest.raises(ValueError, match="min_range_m"):
        LidarSim(cfg, room, seed=0)


def test_embree_and_pybullet_backends_agree(room):
    scans = [LidarSim(LidarConfig(model="vlp16", azimuth_resolution_deg=0.576, backend=b), room, 0)
             .scan(static_pose(SENSOR), 0.0) for b in ("embree", "pybullet")]
    diff = np.abs(scans[0].range_m - scans[1].range_m)
    assert np.mean(diff < 0.01) >= 0.999


def test_pose_sampled_per_sequence_matches_per_ray(room):
    """A turning, accelerating vehicle: interpolating the pose within each 55 µs sequence changes nothing."""
    def pose_at(t):
        t = np.asarray(t) - 3.0
        pos = SENSOR + np.stack([4 * t + 3 * t ** 2, np.sin(5 * t), 0.5 * t], axis=1)
        return pos, rotation_body_to_ned(0.1 * np.sin(9 * t), 0.05 * t, 2.0 * t)
    sim = LidarSim(LidarConfig(model="vlp32c", mount_rpy_deg=(0, -30, 0), mount_offset_m=(0.1, 0, 0.2)), room, 0)
    a = sim.scan(pose_at, 3.0)
    b = sim.scan(pose_at, 3.0, pose_samples="sequence")
    assert np.abs(a.points_ned - b.points_ned).max() < 1e-5
    assert np.array_equal(a.time_s, b.time_s)


def test_partial_casts_join_into_the_full_rotations(room):
    sim = LidarSim(LidarConfig(model="vlp16"), room, seed=0)
    full = [sim.scan(static_pose(SENSOR), t) for t in (0.0, 0.1)]
    both = np.concatenate([f.points_ned for f in full])
    az = np.concatenate([f.azimuth_rad for f in full])
    for n0, count in ((0, 1), (1700, 200), (1799, 1), (950, 1800), (10, 3000)):
        part = sim.cast_sequences(static_pose(SENSOR), n0, count)
        sl = slice(n0 * 16, (n0 + count) * 16)
        assert np.allclose(part.points_ned, both[sl], atol=1e-9) and np.allclose(part.azimuth_rad, az[sl])
        assert np.array_equal(part.sequence, np.repeat(np.arange(n0, n0 + count), 16))
