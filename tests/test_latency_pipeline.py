"""The scan-to-setpoint path: a rotation is complete on its last firing, and its packets go through
registration and Algorithm 1 while it streams in, with exactly the map and kept set of inserting the
whole scan at once (real loopback sockets, a real PointMap; the reference is ``PointMap.insert`` of the
finished scan, itself checked against the brute-force loop in test_perception_insert.py)."""
from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from mission.config import LidarConfig
from mission.flight.controller import ScanFeed
from mission.lidar.driver import LidarDriver, LidarError
from mission.lidar.models import beam_pattern, mount_transform
from mission.perception import PointMap
from mission.lidar.pose_buffer import PoseBuffer
from mission.lidar.registration import register
from mission.lidar.velodyne import RotationAssembler

PORT = 23720          # 23720-23725: this file's own ports
DELTA_M = 0.2


def _packets(n_rotations: int) -> list[bytes]:
    from sim.lidar import LidarSim, TableCaster, static_pose
    from sim.velodyne_tx import PacketEncoder
    sim = LidarSim(LidarConfig(), TableCaster(), seed=0)
    enc = PacketEncoder(sim.pattern)
    return [p.data for k in range(n_rotations) for p in enc.feed(sim.scan(static_pose([0.0, 0.0, -20.0]), 0.1 * k))]


def _rotations(packets: list[bytes]):
    asm = RotationAssembler(beam_pattern(LidarConfig()))
    out = []
    for p in packets:
        out += asm.push(p)
    return [r.select(r.valid) for r in out]


def _moving_poses() -> PoseBuffer:
    poses = PoseBuffer(history_s=10.0)
    for k in range(200):                                   # a moving, turning vehicle, 100 Hz
        t = 0.01 * k
        poses.add_position(t, (2.0 * t, 0.5 * t, -20.0 + 0.1 * t), (2.0, 0.5, 0.1))
        poses.add_attitude(t, 0.02 * np.sin(5 * t), 0.01, 0.8 * t)
    return poses


def _send(port: int, packets: list[bytes], delay_s: float = 0.2, pace_s: float = 0.0005) -> threading.Thread:
    def run():
        time.sleep(delay_s)                                # the sensor streams while the caller waits
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for p in packets:
                s.sendto(p, ("127.0.0.1", port))
                if pace_s:
                    time.sleep(pace_s)
    th = threading.Thread(target=run)
    th.start()
    return th


def _setup(port: int, covered_until_s: float):
    """A driver registering with a moving vehicle's poses, and a feed over a map that already holds
    rotation 0 (so the scan that follows is tested against a real O_{t-1})."""
    cfg = LidarConfig()
    pattern, mount, poses = beam_pattern(cfg), mount_transform(cfg), _moving_poses()
    rot0 = _rotations(_packets(2))[0]
    from mission.lidar.velodyne import points_in_sensor_frame
    prefill = PointMap(DELTA_M)
    prefill.insert(register(points_in_sensor_frame(rot0, pattern), rot0.time_s, mount, poses))
    drv = LidarDriver(f"udp:127.0.0.1:{port}", pattern)
    drv.set_registration(lambda xyz, t: register(xyz, t, mount, poses), lambda: covered_until_s)
    return drv, ScanFeed(prefill.copy()), prefill, mount, poses, float(rot0.time_s[0])


def test_a_rotation_is_complete_on_its_last_firing_without_waiting_for_the_next_packet():
    """Only rotations 0 and 1 are sent, nothing after: rotation 1 must still arrive (the wrap into
    rotation 2 never comes), equal to what the assembler cuts from the full stream."""
    pattern = beam_pattern(LidarConfig())
    all_packets = _packets(3)
    want = _rotations(all_packets)
    per_rotation = len(all_packets) // 3
    drv = LidarDriver(f"udp:127.0.0.1:{PORT}", pattern)
    try:
        sender = _send(PORT, all_packets[:2 * per_rotation])
        first = drv.next_rotation(0.0, timeout_s=10.0, silence_s=5.0)
        second = drv.next_rotation(first.time_s.max(), timeout_s=10.0, silence_s=5.0)
        sender.join()
        for got, ref in ((first, want[0]), (second, want[1])):
            np.testing.assert_array_equal(got.time_s, ref.time_s)
            np.testing.assert_array_equal(got.points.range_m, ref.range_m)
        assert drv.early_rotations >= 2 and drv.late_returns == 0
        assert second.ready_s >= second.arrival_s          # arrival: the kernel's stamp of the last packet
    finally:
        drv.close()


@pytest.mark.parametrize("coverage", ["all", "half"])
def test_inserting_packets_as_they_arrive_equals_inserting_the_whole_scan(coverage):
    """Rotation 0 streams in while the call waits for a scan that begins after its first return: none of
    rotation 0 may enter the map; rotation 1 is inserted packet by packet (poses known for all of it, or
    only for its first half: the rest is registered and inserted when it completes)."""
    known = {"all": 2.0, "half": 0.15}[coverage]
    drv, feed, prefill, mount, poses, t0 = _setup(PORT + 1, known)
    try:
        feed.begin()
        sender = _send(PORT + 1, _packets(3))
        rot = drv.next_rotation(t0 + 1e-3, timeout_s=10.0, silence_s=5.0, consume=feed.consume, discard=feed.discard)
        sender.join()
        assert rot.time_s.min() >= 0.1 - 1e-3             # rotation 1, not the rest of rotation 0
        whole = register(rot.xyz_sensor, rot.time_s, mount, poses)
        np.testing.assert_array_equal(rot.points_ned, whole)
        ref = prefill.copy()
        ref_kept = ref.insert(whole)
        assert rot.kept is not None and 0 < ref_kept.sum() < len(ref_kept)
        np.testing.assert_array_equal(rot.kept, ref_kept)
        np.testing.assert_array_equal(feed.map.points, ref.points)
        assert len(feed.inserts) > 3 and feed.rebuilds == 0  # really piece by piece
    finally:
        drv.close()


def test_a_rotation_lost_half_way_is_taken_out_of_the_map_again():
    """A packet of rotation 1 is lost after half of it entered the map: the map goes back to O_{t-1}
    and the step gets rotation 2, inserted exactly."""
    drv, feed, prefill, mount, poses, t0 = _setup(PORT + 2, 2.0)
    packets = _packets(4)
    per_rotation = len(packets) // 4
    lossy = packets[:per_rotation + per_rotation // 2] + packets[per_rotation + per_rotation // 2 + 1:]
    try:
        feed.begin()
        sender = _send(PORT + 2, lossy)
        rot = drv.next_rotation(t0 + 1e-3, timeout_s=10.0, silence_s=5.0, consume=feed.consume, discard=feed.discard)
        sender.join()
        assert rot.time_s.min() >= 0.2 - 1e-3 and feed.rebuilds == 1
        ref = prefill.copy()
        np.testing.assert_array_equal(rot.kept, ref.insert(register(rot.xyz_sensor, rot.time_s, mount, poses)))
        np.testing.assert_array_equal(feed.map.points, ref.points)
    finally:
        drv.close()


def test_a_scan_that_never_completes_leaves_the_map_as_it_was():
    drv, feed, prefill, mount, poses, t0 = _setup(PORT + 3, 2.0)
    packets = _packets(2)
    try:
        feed.begin()
        sender = _send(PORT + 3, packets[: len(packets) * 3 // 4])   # rotation 1 stops half-way
        with pytest.raises(LidarError, match="no complete LIDAR rotation"):
            drv.next_rotation(t0 + 1e-3, timeout_s=1.5, silence_s=5.0, consume=feed.consume, discard=feed.discard)
        sender.join()
        assert feed.rebuilds == 1
        np.testing.assert_array_equal(feed.map.points, prefill.points)
        # the restored map is a working map: inserting into it gives what inserting into O_{t-1} gives
        probe = np.random.default_rng(0).uniform(-30, 30, size=(500, 3)) + np.array([0, 0, -5.0])
        np.testing.assert_array_equal(feed.map.insert(probe), prefill.copy().insert(probe))
    finally:
        drv.close()
