"""How the simulator and the stand-in Velodyne stamp packets (GPS-synced, free-running, sim), checked on
real sockets against the simulator's own SYSTEM_TIME and boot clock."""
from __future__ import annotations

import collections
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


def _loaded_sitl_system_time(n: int, drift: float = 0.2, u0: float = 1797500000.0):
    """SYSTEM_TIME of a loaded SITL, 1 Hz of boot time: UTC − boot = u0 + drift · boot (its boot clock runs
    slow of the host's UTC), ``time_boot_ms`` truncated to the ms as PX4 sends it. (boot s, u s) pairs and the
    true u(boot)."""
    def truth(b):
        return u0 + drift * b
    out = []
    for k in range(n):
        b_true = 1.0 + k + 0.0003 * k                       # not on the ms grid
        b_ms = np.floor(b_true * 1e3) / 1e3
        unix = b_true + truth(b_true)
        out.append((b_ms, unix - b_ms))
    return out, truth


def test_utc_offset_follows_a_loaded_sitls_drifting_clock_to_the_ms():
    """PX4 SIH under load: UTC − boot grows 0.2 s per boot second. The least of the last 10 samples (the
    estimator before 2026-12-17) lagged 1.8 s and the controller refused every packet as 2 s early; carried at
    the fitted drift, the estimate is within the 1 ms truncation between and after samples."""
    from mission.lidar.clock import UtcOffset
    samples, truth = _loaded_sitl_system_time(30)
    est = UtcOffset()
    for b, u in samples:
        est.add(b, u)
        for x in (b, b + 0.37, b + 0.99) if b > 1.5 else (b,):              # one sample: no drift known yet
            assert abs(est.at(x) - truth(x)) < 1.5e-3
    assert est.rate == pytest.approx(0.2, abs=1e-3)
    assert min(u for _, u in samples[-10:]) - truth(samples[-1][0]) < -1.7      # the old estimate's lag
    flat = UtcOffset()
    for b, u in [(1.0, 5.0004), (2.0, 5.0001), (3.0, 5.0009)]:                  # no drift: the least sample
        flat.add(b, u)
    assert flat.at(10.0) == pytest.approx(5.0001 + flat.rate * (10.0 - 2.0)) and abs(flat.rate) < 1e-3
    flat.add(4.0, 50.0)                                                         # a new UTC source: afresh
    assert flat.at(4.5) == 50.0 and flat.rate == 0.0
    assert UtcOffset().at(1.0) is None


def test_the_stand_ins_gps_offset_follows_a_loaded_sitls_drift_without_a_jump():
    """At 0.2 s per s of drift the 2 % slew fell behind by 1 s in 6 s and then stepped (the azimuth refusals
    of the PX4 SITL flight); with the drift rate added it tracks the target with no step."""
    from mission.lidar.clock import UtcOffset
    from sim.velodyne_standin import MAX_SLEW, slewed_offset
    samples, truth = _loaded_sitl_system_time(40)
    est, applied, offsets = UtcOffset(), None, []
    for k in range(1, 19001):                                  # 38 s of 2 ms ticks
        boot = 1.0 + 0.002 * k
        while samples and samples[0][0] <= boot:
            est.add(*samples.pop(0))
        applied = slewed_offset(applied, est.at(boot), boot, est.rate)
        offsets.append(applied[0] - truth(boot))
    err = np.array(offsets)
    assert np.all(np.abs(np.diff(err)) <= (MAX_SLEW + 0.21) * 0.002)          # continuous
    assert np.abs(err[7000:]).max() < 2e-3              # on UTC from boot 15 s (the first 0.2 s gap closes at 2 %/s)


def _gps_stand_in_state():
    """What :meth:`StandInVelodyne._sensor_clock` reads and writes of a GPS-synced stand-in, without its threads
    and link: the SYSTEM_TIME estimate, the applied offset, the UTC source and its log."""
    import threading
    import types
    from mission.lidar.clock import UtcOffset
    return types.SimpleNamespace(clock="gps", _utc=UtcOffset(), _utc_lock=threading.Lock(), _applied=None,
                                 utc_source="", clock_log=collections.deque(maxlen=64))


def test_packets_cast_after_a_stall_are_stamped_at_their_own_firing_time():
    """The stand-in casts every sequence it missed in one go after a stall of its thread (a loaded host). Its
    stamps' offset moved meanwhile; stamped with the new offset, the first packet after the stall stepped by
    the offset's change (0.2 s of stall at 5 %/s: 10 ms, 3,600 × 0.01° of azimuth) and the controller refused it.
    The clock of each tick carries the offset's move since the last one, so the stamps run on without a step."""
    from sim.velodyne_standin import StandInVelodyne
    samples, _ = _loaded_sitl_system_time(40, drift=0.05)
    me = _gps_stand_in_state()
    for b, u in samples[:6]:
        me._utc.add(b, u)
    ticks = [6.0 + 0.002 * k for k in range(200)] + [6.6 + 0.002 * k for k in range(50)]   # a 0.2 s stall
    clocks = [StandInVelodyne._sensor_clock(me, b) for b in ticks]
    for (b0, c0), (b1, c1) in zip(zip(ticks, clocks), zip(ticks[1:], clocks[1:])):
        fired = np.linspace(b0, b1, 5)[1:]                    # the firings cast at tick b1, with c1
        stamps = np.concatenate([[c0.stamp_s(b0)], c1.stamp_s(fired)])
        rate = np.diff(stamps) / np.diff(np.concatenate([[b0], fired]))
        assert np.all(np.abs(rate - 1.0) <= 0.08), (b0, b1, rate)    # stamps advance with the firings (±8 %)


def test_the_stand_ins_stamps_do_not_step_when_its_offset_slews_at_full_rate():
    """Under load the stand-in ticks irregularly (2-30 ms) while each new SYSTEM_TIME moves its UTC target; the
    offset then slews at its bound (MAX_SLEW + the drift). The offset's change per tick, a difference of two
    ~1.8e9 s floats (2.4e-7 s per ulp), came out above that bound, read as a jump, and the packets fired during
    the tick got no move: stamps stepped by the tick's whole slew (0.82 ms here; 0.4-0.9 ms seen from PX4 beside
    two busy loops, refused by the controller's azimuth check, ±2° = ±0.55 ms of spin)."""
    from sim.velodyne_standin import StandInVelodyne
    rng = np.random.default_rng(0)
    samples, _ = _loaded_sitl_system_time(60, drift=0.05)
    me = _gps_stand_in_state()
    period = 24 * 55.296e-6                                       # a VLP-16 packet: 24 firing sequences
    boot, n, fed, steps = 6.0, int(6.0 / period) + 1, 0, []
    last = None
    while boot < 50.0:
        while fed < len(samples) and samples[fed][0] <= boot:
            me._utc.add(*samples[fed])
            fed += 1
        boot += rng.choice([0.002, 0.002, 0.004, 0.01, 0.03]) + rng.normal(0.0, 5e-4)   # a loaded host's ticks
        clock = StandInVelodyne._sensor_clock(me, boot)
        while (n + 1) * period <= boot:                           # the packets completed by this tick
            stamp = float(clock.stamp_s(n * period))
            if last is not None:
                steps.append(stamp - last - period)               # beyond the packet's own duration
            last, n = stamp, n + 1
    assert len(steps) > 30000 and float(np.max(np.abs(steps))) < 0.3e-3, float(np.max(np.abs(steps)))


_PERIOD, _UTC_MINUS_BOOT = 1.3e-3, 1797500000.25      # a VLP-16 packet's duration; the autopilot's UTC − boot


def _fed_auto_clock(n: int, arrival_of, stamp_of=lambda fired: (fired + _UTC_MINUS_BOOT) % 3600.0):
    """`auto` fed n packets fired every packet period from boot 2.0 s (GPS-synced stamps unless ``stamp_of``),
    packet k arriving at boot ``arrival_of(k, fired)`` (boot = mono − m0): (clock, each boot_s, packet decided at)."""
    from mission.lidar.clock import BootClock, LidarClock
    m0 = time.monotonic()
    boot = BootClock(lambda: [(m0 + 0.02 * k, 0.02 * k) for k in range(-100, 500)])
    clock = LidarClock("auto", boot, unix_minus_boot=lambda: (2.0, _UTC_MINUS_BOOT), packet_s=_PERIOD)
    got, decided_at = [], None
    for k in range(n):
        fired = 2.0 + k * _PERIOD                                  # boot s of the packet's first firing
        got.append(clock.boot_s(stamp_of(fired), m0 + arrival_of(k, fired)))
        if decided_at is None and clock.kind is not None:
            decided_at = k
    return clock, got, decided_at


def _worst_time_error_s(got: list) -> float:
    return max(abs(t - (2.0 + k * _PERIOD)) for k, t in enumerate(got) if t is not None)


def test_auto_waits_out_a_burst_of_late_packets_before_it_decides():
    """The stand-in's first cast loaded numba's kernels (0.7-1.2 s), and the packets fired meanwhile arrived in one
    burst, the first 0.85 s late: none of the 12 that `auto` decided on was on time, their least delay matched
    neither clock, and a GPS-synced sensor was taken for a free-running one. Packets whose arrivals span much
    less than their stamps came in a burst: `auto` waits for packets nearer their firing time."""
    from mission.lidar.clock import MATCH_S
    # fired while the sender stalled (before 2.85 s): one burst at 2.85 s; then each on time
    clock, got, decided_at = _fed_auto_clock(1200, lambda k, fired: 2.85 + 1e-6 * k if fired < 2.85
                                             else fired + _PERIOD + 2e-4)
    # decided once packets within MATCH_S of their firing came (the burst's tail: 0.5 s late), not on its head
    assert clock.kind == "gps" and (0.85 - MATCH_S) / _PERIOD <= decided_at <= 0.85 / _PERIOD, (clock.kind, decided_at)
    assert 0.0 < clock.detected_least_delay_s["gps"] <= MATCH_S < abs(clock.detected_least_delay_s["sim"])
    assert _worst_time_error_s(got) < 1e-6


def test_auto_does_not_take_a_catching_up_gps_sensor_for_a_free_running_one():
    """Beside two busy loops, 1 PX4 flight in 8 (2026-12-22) took the GPS-synced stand-in for a free-running
    sensor, deciding on its first 12 packets. The stand-in had stalled, and it sent what fired meanwhile while
    the host kept preempting it: late, but spread out (here at 1.6× the firing rate), so not a burst. `sensor`
    is the verdict left when no clock matches; `auto` gives it only on SENSOR_EVIDENCE_S of packets, against the
    least delay of all of them, so the packets on time after the catch-up find the GPS sync."""
    from mission.lidar.clock import MATCH_S, SENSOR_EVIDENCE_S
    # stalled 0.8 s, then catching up at 1.6× the firing rate until on time
    clock, got, decided_at = _fed_auto_clock(3000, lambda k, fired: max(2.8 + 0.8e-3 * k, fired + _PERIOD + 2e-4))
    assert clock.kind == "gps", (clock.kind, decided_at, clock.detected_least_delay_s)
    assert abs(clock.detected_least_delay_s["gps"]) <= MATCH_S < abs(clock.detected_least_delay_s["sim"])
    assert 0.8e-3 * decided_at <= SENSOR_EVIDENCE_S            # found within the evidence a `sensor` verdict needs
    assert _worst_time_error_s(got) < 1e-6


def test_auto_takes_a_free_running_sensor_on_a_second_of_packets():
    """A free-running count (its hour 1,234.5 s off UTC and boot time): `sensor`, once SENSOR_EVIDENCE_S of its
    packets matched neither clock; its returns are then timed by the least delay (the floor, 0.2 ms here)."""
    from mission.lidar.clock import SENSOR_EVIDENCE_S
    clock, got, _ = _fed_auto_clock(1200, lambda k, fired: fired + _PERIOD + 2e-4 + 1e-3 * (k % 7 == 3),
                                    stamp_of=lambda fired: (fired + 1234.5) % 3600.0)
    assert clock.kind == "sensor" and SENSOR_EVIDENCE_S <= clock.detected_after_s <= SENSOR_EVIDENCE_S + 0.05, \
        clock.detected_after_s
    assert got[-1] == pytest.approx(2.0 + 1199 * _PERIOD, abs=3e-4)
