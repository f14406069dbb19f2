"""`lidar.time_source: auto` against the simulator stamping as each kind of real sensor: the right clock is
found within the first rotation judged (a free-running one, the verdict when no clock matches, after
``SENSOR_EVIDENCE_S`` of packets) and every return's time is right on the autopilot's boot clock."""
from __future__ import annotations

import math
import socket
import threading

import numpy as np
import pytest

from mission.config import Config
from mission.lidar.clock import SENSOR_EVIDENCE_S

PACKETS_PER_ROTATION = 75             # VLP-16, 0.2° at 10 Hz


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _StampEraser:
    """A relay that zeroes every packet's timestamp: a sensor whose clock is of no use (receive time only)."""

    def __init__(self, listen: int, to: int):
        self.rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)     # a loaded machine: lose nothing
        self.rx.bind(("127.0.0.1", listen))
        self.rx.settimeout(0.05)
        self.tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.to, self.stop = ("127.0.0.1", to), threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self.stop.is_set():
            try:
                data = bytearray(self.rx.recv(2048))
            except socket.timeout:
                continue
            data[1200:1204] = b"\0\0\0\0"
            self.tx.sendto(bytes(data), self.to)

    def close(self):
        self.stop.set()
        self.thread.join(2)
        self.rx.close()
        self.tx.close()


@pytest.mark.parametrize("kind", ["sim", "gps", "sensor", "receive"])
def test_auto_finds_the_clock_within_a_rotation_and_times_the_returns(sitl_link, kind):
    cfg = Config()
    cfg.lidar.sim_clock = "gps" if kind == "receive" else kind
    cfg.lidar.sim_sensor_uptime_s = 3594.0           # a free-running sensor wraps its hour 6 s after boot (after auto)
    eraser = None
    try:
        with sitl_link(cfg, speedup=2.0) as s:
            port = _free_port() if kind == "receive" else s.lidar_port
            eraser = _StampEraser(s.lidar_port, port) if kind == "receive" else None
            drv, link = s.lidar_driver(f"udp:127.0.0.1:{port}"), s.link
            rots, received_at = [], []
            while len(rots) < 3 or (kind == "sensor" and rots[-1].time_s[0] < 6.5):
                rots.append(drv.next_rotation(link.poses.latest_time_s, 5.0, 2.0))
                received_at.append(s.sitl.t)
            summary = drv.summary()
    finally:
        if eraser is not None:
            eraser.close()
    clock = summary["clock"]
    judged = PACKETS_PER_ROTATION                    # packets judged against the clocks before the verdict
    if kind == "sensor":                             # SENSOR_EVIDENCE_S of packets, at 10 rotations per autopilot s
        judged *= 1.1 * (1 + 10 * 2.0 * SENSOR_EVIDENCE_S)
    assert clock["kind"] == kind and clock["detected_after_packets"] <= judged, clock
    if kind in ("sim", "gps"):                       # the evidence: the least delay against that clock
        assert abs(clock["detected_least_delay_s"][kind]) <= 0.5, clock
    assert summary["rejected_total"] == 0 and summary["rotations"]["with_holes"] == 0, summary
    if kind == "sensor":
        assert clock["hour_wraps"] == 1 and clock["offset_s"] == pytest.approx(-3594.0, abs=0.03)
    spin = 2 * math.pi * cfg.lidar.rotation_hz
    # exact where the stamps map exactly (0.01° block azimuths: ≤ 3 µs); else within the least receive delay
    tol = 1e-5 if kind in ("sim", "gps") else 0.03
    worst = 0.0
    for rot, t_rx in zip(rots, received_at):
        # the simulator's head is phase-locked: a return at azimuth a fired at a / spin (mod one rotation)
        err = (rot.time_s - rot.points.azimuth_rad / spin + 0.05) % 0.1 - 0.05
        worst = max(worst, float(np.abs(err).max()))
        assert len(rot.time_s) > 20000 and -tol < t_rx - rot.time_s[-1] < 1.0
    assert worst < tol, (kind, worst)
