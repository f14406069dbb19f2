"""The Velodyne UDP driver over a real loopback socket: rotations, garbage, silence."""
from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from mission.config import LidarConfig
from mission.lidar.driver import LidarDriver, LidarError, parse_udp_address
from mission.lidar.models import beam_pattern
from mission.lidar.velodyne import RotationAssembler, points_in_sensor_frame

PORT = 23690


def _packets(n_rotations: int):
    from sim.lidar import LidarSim, TableCaster, static_pose
    from sim.velodyne_tx import PacketEncoder
    sim = LidarSim(LidarConfig(), TableCaster(), seed=0)
    enc = PacketEncoder(sim.pattern)
    return [p.data for k in range(n_rotations) for p in enc.feed(sim.scan(static_pose([0.0, 0.0, -20.0]), 0.1 * k))]


def test_rotations_arrive_and_garbage_is_counted_not_fatal():
    packets = _packets(3)
    pattern = beam_pattern(LidarConfig())
    want = []
    asm = RotationAssembler(pattern)
    for p in packets:
        want += asm.push(p)
    assert len(want) >= 2
    drv = LidarDriver(f"udp:127.0.0.1:{PORT}", pattern)
    rng = np.random.default_rng(0)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for i, p in enumerate(packets):
                if i % 50 == 0:
                    s.sendto(rng.integers(0, 256, 1206, dtype=np.uint8).tobytes(), ("127.0.0.1", PORT))
                    s.sendto(b"\xff\xee" * 10, ("127.0.0.1", PORT))
                s.sendto(p, ("127.0.0.1", PORT))
                time.sleep(0.0005)                   # a sensor's pace, not a burst the socket buffer drops
        rot = drv.next_rotation(after_boot_s=0.0, timeout_s=10.0, silence_s=5.0)
        first = want[0].select(want[0].valid)
        assert len(rot.time_s) == len(first) > 1000
        np.testing.assert_allclose(rot.time_s, first.time_s)
        np.testing.assert_allclose(rot.xyz_sensor, points_in_sensor_frame(first, pattern))
        later = drv.next_rotation(after_boot_s=rot.time_s.max(), timeout_s=10.0, silence_s=5.0)
        assert later.time_s.min() >= rot.time_s.max()
        assert drv.bad_packets >= 2 * (len(packets) // 50) and drv.packets == len(packets)
    finally:
        drv.close()


def test_silence_and_bad_addresses():
    pattern = beam_pattern(LidarConfig())
    drv = LidarDriver(f"udp:127.0.0.1:{PORT + 1}", pattern)
    try:
        with pytest.raises(LidarError, match="LIDAR silent") as e:
            drv.next_rotation(0.0, timeout_s=5.0, silence_s=0.3)
        assert e.value.silent
        with pytest.raises(LidarError, match="cannot listen"):
            LidarDriver(f"udp:127.0.0.1:{PORT + 1}", pattern)      # port already taken
    finally:
        drv.close()
    with pytest.raises(LidarError, match="expected udp:HOST:PORT"):
        parse_udp_address("udp:localhost:lidar")
    assert parse_udp_address("udp:0.0.0.0:2368") == ("0.0.0.0", 2368)
    assert parse_udp_address("2370") == ("0.0.0.0", 2370)


@pytest.mark.parametrize("coverage", ["all", "half"])
def test_registering_packets_as_they_arrive_equals_registering_the_whole_scan(coverage):
    """The receiver thread registers packets while the rotation streams in; the result must be exactly
    what registering the finished rotation at once gives — with poses known for the whole scan, and with
    poses known only for its first half (the rest is registered at the rotation's end)."""
    from mission.lidar.models import mount_transform
    from mission.lidar.pose_buffer import PoseBuffer
    from mission.lidar.registration import register

    packets = _packets(3)
    cfg = LidarConfig()
    pattern = beam_pattern(cfg)
    poses = PoseBuffer(history_s=10.0)
    for k in range(200):                                   # a moving, turning vehicle, 100 Hz
        t = 0.01 * k
        poses.add_position(t, (2.0 * t, 0.5 * t, -20.0 + 0.1 * t), (2.0, 0.5, 0.1))
        poses.add_attitude(t, 0.02 * np.sin(5 * t), 0.01, 0.8 * t)
    mount = mount_transform(cfg)
    known_until = {"all": 2.0, "half": 0.05}[coverage]
    drv = LidarDriver(f"udp:127.0.0.1:{PORT + 3}", pattern)
    drv.set_registration(lambda xyz, t: register(xyz, t, mount, poses), lambda: known_until)
    def send():                                            # the sensor streams while the controller waits
        time.sleep(0.2)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for p in packets:
                s.sendto(p, ("127.0.0.1", PORT + 3))
                time.sleep(0.0005)

    sender = threading.Thread(target=send)
    try:
        sender.start()
        rot = drv.next_rotation(after_boot_s=0.0, timeout_s=10.0, silence_s=5.0)
        sender.join()
        assert rot.points_ned is not None and len(rot.points_ned) == len(rot.time_s) > 1000
        whole = register(rot.xyz_sensor, rot.time_s, mount, poses)
        np.testing.assert_array_equal(rot.points_ned, whole)
    finally:
        drv.close()
