"""How the simulator and the stand-in Velodyne stamp packets (GPS-synced, free-running, sim), checked on
real sockets against the simulator's own SYSTEM_TIME and boot clock."""
from __future__ import annotations

import socket
import time

import numpy as np
import pytest
from pymavlink import mavutil

from mission.config import Config
from mission.lidar.velodyne import parse_packet
from sim.sitl import Sitl, SitlThread
from sim.velodyne_standin import StandInVelodyne
from sim.velodyne_tx import EncodeError, SensorClock


def _receiver(port: int) -> socket.socket:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", port))
    rx.settimeout(0.2)
    return rx


def _stamps(rx: socket.socket, sitl: Sitl, seconds: float) -> np.ndarray:
    """(K, 2): packet stamp (s past the hour), sim time at receipt."""
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            data = rx.recv(2048)
        except socket.timeout:
            continue
        out.append((parse_packet(data).timestamp_us * 1e-6, sitl.t))
    return np.array(out).reshape(-1, 2)


def _fold(d):
    return (np.asarray(d) + 1800.0) % 3600.0 - 1800.0


def test_sensor_clock_stamps_and_errors():
    assert SensorClock.make("gps", 1_797_000_123.0).stamp_s(10.0) == pytest.approx((1_797_000_133.0) % 3600.0)
    assert SensorClock.make("sensor", sensor_uptime_s=3599.0).stamp_s(2.0) == pytest.approx(1.0)
    with pytest.raises(EncodeError, match="'ntp'"):
        SensorClock("ntp")


@pytest.mark.parametrize("kind", ["gps", "sensor"])
def test_simulator_stamps_its_packets_as_set(sim_instance, kind):
    cfg = Config()
    cfg.lidar.sim_clock, cfg.lidar.sim_sensor_uptime_s = kind, 3590.0
    sitl = Sitl(cfg, instance=sim_instance, speedup=2.0)
    rx = _receiver(cfg.lidar.port + sim_instance)
    mav = mavutil.mavlink_connection(f"udpin:127.0.0.1:{cfg.autopilot.api_port + sim_instance}")
    try:
        with SitlThread(sitl):
            st = mav.recv_match(type="SYSTEM_TIME", blocking=True, timeout=10)
            got = _stamps(rx, sitl, 0.6)
    finally:
        rx.close()
        mav.close()
    assert st is not None and len(got) > 300
    lag = got[:, 1] - got[:, 0]                     # receipt (sim time) − stamp, on the stamp's clock
    if kind == "gps":                               # SYSTEM_TIME: UTC − boot, exact to the ms
        u = st.time_unix_usec * 1e-6 - st.time_boot_ms * 1e-3
        assert u == pytest.approx(sitl.utc_at_boot_s, abs=1e-3)
        lag = _fold(got[:, 1] + u - got[:, 0])
    else:                                           # counts from 3590 s at boot: wrapped 10 s in? not yet
        lag = _fold(got[:, 1] + 3590.0 - got[:, 0])
    assert 0.0 <= lag.min() and np.median(lag) < 0.1


@pytest.mark.parametrize("kind", ["gps", "sensor", "sim"])
def test_stand_in_velodyne_follows_the_autopilots_clock(sim_instance, kind):
    """The stand-in, posed and timed over a second MAVLink link (here the simulator's API stream, its own
    LIDAR off), stamps on the autopilot's clock: UTC from SYSTEM_TIME, a free-running count, or boot time."""
    cfg = Config()
    sitl = Sitl(cfg, instance=sim_instance, speedup=2.0, lidar=False)
    port = cfg.lidar.port + sim_instance
    rx = _receiver(port)
    try:
        with SitlThread(sitl):
            t_before = sitl.t
            with StandInVelodyne(f"udpin:127.0.0.1:{cfg.autopilot.api_port + sim_instance}", ("127.0.0.1", port),
                                 clock=kind, sensor_uptime_s=100.0) as s:
                deadline = time.monotonic() + 10
                while not (s.has_position and s.packets_sent > 100) and time.monotonic() < deadline:
                    time.sleep(0.05)
                start_t = sitl.t
                got = _stamps(rx, sitl, 0.6)
                source, stamp_offset = s.utc_source, s.stream.encoder.clock.offset_s
    finally:
        rx.close()
    assert len(got) > 300                           # ~750 packets per autopilot second, at speedup 2
    if kind == "sensor":                            # it powered up (count 100 s) when the stand-in started
        assert 100.0 - start_t <= stamp_offset <= 100.0 - t_before
    offset = {"sim": 0.0, "gps": sitl.utc_at_boot_s, "sensor": stamp_offset}[kind]
    lag = _fold(got[:, 1] + offset - got[:, 0])
    assert abs(np.median(lag)) < 0.1
    if kind == "gps":
        assert source == "SYSTEM_TIME"


def test_the_stand_ins_gps_offset_slews_and_never_jumps():
    """PX4 SIH SITL's boot clock runs 0.6 % slow of UTC (UTC − boot grows 6 ms/s): the stand-in's stamps
    follow by slewing at most MAX_SLEW of the boot time elapsed, so a GPS-synced stamp never jumps; a change
    of over 1 s (a new UTC source) is taken at once, and a boot estimate stepping back moves nothing."""
    from sim.velodyne_standin import MAX_SLEW, slewed_offset
    applied = slewed_offset(None, 100.0, 5.0)
    assert applied == (100.0, 5.0)
    offsets = [applied[0]]
    for k in range(1, 4001):                                  # 8 s of 2 ms ticks; the target drifts 6 ms/s
        boot = 5.0 + 0.002 * k
        applied = slewed_offset(applied, 100.0 + 0.006 * (boot - 5.0) + (0.05 if k > 500 else 0.0), boot)
        offsets.append(applied[0])
    steps = np.diff(offsets)
    assert np.all(np.abs(steps) <= MAX_SLEW * 0.002 + 1e-12)            # ≤ 40 µs per 2 ms tick: continuous
    assert offsets[-1] == pytest.approx(100.0 + 0.006 * 8.0 + 0.05, abs=1e-9)   # caught up with a 50 ms step
    assert slewed_offset(applied, applied[0] + 0.01, applied[1] - 0.5) == (applied[0], applied[1])   # back: still
    assert slewed_offset(applied, applied[0] + 2.0, applied[1] + 0.002)[0] == applied[0] + 2.0       # a new source
