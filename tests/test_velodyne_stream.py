"""sim.velodyne_tx streaming: real UDP sockets on 127.0.0.1, pacing on the sim clock, refused ports, the sim's stream."""
import socket
import time

import numpy as np
import pytest

from mission.config import Config, LidarConfig
from mission.lidar.velodyne import PACKET_SIZE, RotationAssembler
from sim.lidar import LidarSim, static_pose
from sim.vehicle import Vehicle
from sim.velodyne_tx import VelodyneStreamer, encode_packets, make_streamer
from sim.world import World
from room import SENSOR, room_scene


@pytest.fixture(scope="module")
def room():
    w = World(room_scene(), with_pybullet=False)
    yield w
    w.close()


@pytest.fixture()
def receiver():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))                      # a free port from the OS
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    sock.settimeout(5.0)
    yield sock
    sock.close()


def _receive(sock, n, timeout_s=10.0):
    got, end = [], time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < end:
        try:
            got.append((sock.recvfrom(2048)[0], time.monotonic()))
        except socket.timeout:
            break
    return got


def test_streamer_delivers_a_rotation_paced_on_the_sim_clock(room, receiver):
    sim = LidarSim(LidarConfig(model="vlp16"), room, seed=0)
    scan = sim.scan(static_pose(SENSOR), 5.0)
    expected = encode_packets(scan, sim.pattern)
    speedup = 2.0
    with VelodyneStreamer(sim.pattern, receiver.getsockname(), speedup=speedup) as st:
        t_submit = time.monotonic()
        assert st.submit(scan) == 75
        got = _receive(receiver, 75)
        assert st.wait_idle(5.0)
    assert [g[0] for g in got] == expected                   # all 75, in order, byte for byte
    assert all(len(g[0]) == PACKET_SIZE for g in got)
    # a packet is sent when its last firing is done: the rotation (0.1 sim s) takes >= 0.05 s at 2x
    assert got[-1][1] - t_submit >= 0.1 / speedup * 0.95
    assert st.sent == 75 and st.refused == 0


def test_streamer_follows_a_given_sim_clock(room, receiver):
    sim = LidarSim(LidarConfig(model="vlp16"), room, seed=0)
    scan = sim.scan(static_pose(SENSOR), 1.0)
    clock = {"t": 1.0}
    with VelodyneStreamer(sim.pattern, receiver.getsockname(), clock=lambda: clock["t"]) as st:
        st.submit(scan)
        time.sleep(0.1)
        assert st.sent == 0                                 # sim time stands still: nothing is due
        clock["t"] = 1.05                                   # half a rotation: packets that finished by then
        due = sum(1 for k in range(75) if 1.0 + (k + 1) * 24 * sim.pattern.firing_period_s <= 1.05)
        end = time.monotonic() + 5.0
        while st.sent < due and time.monotonic() < end:
            time.sleep(0.005)
        time.sleep(0.05)
        assert st.sent == due and 30 <= due <= 40
        clock["t"] = 2.0
        assert st.wait_idle(5.0) and st.sent == 75
    assert len(_receive(receiver, 75)) == 75


def test_nobody_listening_never_stops_the_stream(room):
    sim = LidarSim(LidarConfig(model="vlp16", azimuth_resolution_deg=0.576), room, seed=0)
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()                                           # now nobody listens on it
    with VelodyneStreamer(sim.pattern, ("127.0.0.1", port), speedup=50.0) as st:
        n = sum(st.submit(sim.scan(static_pose(SENSOR), 0.1 * k)) for k in range(3)) + st.flush()
        assert st.wait_idle(5.0)
        assert st.sent + st.refused + st.errors == n and st._thread.is_alive()


def test_simulator_stream_sends_rotations_a_receiver_assembles(room, receiver):
    cfg = Config()
    cfg.lidar.port = receiver.getsockname()[1] - 2           # instance 2 adds 2
    vehicle = Vehicle(cfg.vehicle, room, SENSOR)
    stream = make_streamer(cfg, room, vehicle, instance=2, host="127.0.0.1", seed=0)
    assert stream.port == receiver.getsockname()[1]
    asm = RotationAssembler(stream.lidar.pattern, reference_s=0.0)
    rotations, t = [], 0.0
    try:
        while t < 0.3 - 1e-9:
            t += 0.02
            vehicle.step(0.02)
            stream.advance(vehicle.time_s)
            for data, _ in _receive(receiver, stream.packets_sent - asm.packets, 5.0):
                rotations += asm.push(data)
    finally:
        stream.close()
    T = stream.lidar.pattern.firing_period_s
    fired = int(np.floor((vehicle.time_s - stream.lidar.pattern.channel_time_offsets_s.max()) / T)) + 1
    assert stream.packets_sent == fired // 24 and stream.refused == 0
    assert stream.rotations == 3                             # cast: 0.0-0.3 s
    assert len(rotations) == 2                                # 0.0-0.1 and 0.1-0.2 (0.2-0.3 waits for its end)
    for k, rot in enumerate(rotations):
        assert len(rot) == 28800 and rot.valid.all()
        assert rot.time_s[0] == pytest.approx(0.1 * k, abs=1e-6)
        assert np.all(np.diff(rot.time_s) > 0)
    receiver.settimeout(0.05)
    with pytest.raises(socket.timeout):                      # nothing is sent that was not counted
        receiver.recvfrom(2048)
