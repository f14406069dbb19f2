"""The simulator loop: world + vehicle + LIDAR + MAVLink autopilot on one sim clock.

``Sitl(cfg, instance=i, speedup=K).run(stop_event)`` advances physics in fixed steps of
``1 / vehicle.physics_hz`` sim seconds, paced so that sim time runs K times faster than wall time
(``math.inf``: as fast as the CPU allows). Between steps it waits on the MAVLink sockets, so a message
is handled as soon as it arrives and the vehicle acts on it at the next physics step (at most one step
later, ≤ 1 / (physics_hz · K) wall seconds). If the CPU cannot keep up, sim time falls behind
(``stats().real_time_factor`` says by how much); it never skips physics.

Clock relation (what a receiver needs): sim time ``t`` is seconds since boot; MAVLink ``time_boot_ms =
1000 t`` and ``time_usec = 1e6 t``; SYSTEM_TIME ``time_unix_usec = 1e6 (utc_at_boot_s + t)`` (the host's
UTC at start, whole seconds; 0 before the GPS fix for ArduPilot). Velodyne packet timestamps follow
``lidar.sim_clock`` (:class:`sim.velodyne_tx.SensorClock`): ``sim`` ``(t mod 3600) · 1e6`` µs past the
hour; ``gps`` µs past the UTC hour of ``utc_at_boot_s + t``; ``sensor`` a free-running count from
``lidar.sim_sensor_uptime_s`` at boot, wrapping each hour.

Ports (PX4 SITL layout, instance i): the API link listens on ``api_listen_port + i`` (14580+i) and
streams to ``api_port + i`` (14540+i); the ground-station link listens on ``gcs_listen_port + i``
(18570+i) and streams to ``gcs_port`` (14550); LIDAR packets go to ``lidar.port + i`` (2368+i), cast and
sent every ``autopilot.lidar_send_period_s`` of sim time (the firings completed so far), armed or not.

Signing: with a key (``signing_key`` or ``autopilot.signing_key_file``) both links sign what they send
(API link id 0, GCS link id 1) and ignore unsigned, wrongly signed and replayed messages, reported in a
STATUSTEXT at most every ``autopilot.signing_notice_s`` sim seconds (see :mod:`sim.autopilot.link`). Both
links share one :class:`~mission.mavlink.signing.SigningSystem` (one replay table, one clock), whose
timestamp is kept in ``<key file>.sim<instance>.timestamp`` (or ``signing_state_file``) across restarts.
"""
from __future__ import annotations

import copy
import math
import select
import threading
import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from mission.config import Config
from mission.mavlink.signing import SigningSystem, load_key, state_path
from sim.autopilot.core import Autopilot
from sim.autopilot.link import LinkError, UdpLink
from sim.autopilot.personality import get_personality
from sim.vehicle import Vehicle


class SitlError(RuntimeError):
    """The simulator cannot start (ports busy, no spawn point, bad scene)."""


@dataclass
class SitlStats:
    """What a run did: sim and wall seconds, steps, real-time factor, setpoint latencies (wall s)."""
    sim_s: float = 0.0
    wall_s: float = 0.0
    cpu_s: float = 0.0                 # process CPU time (all threads): contention on a shared machine does not count
    steps: int = 0
    lidar_packets: int = 0
    lidar_rotations: int = 0
    latencies_s: list[float] = field(default_factory=list)
    latency_steps: list[int] = field(default_factory=list)

    @property
    def real_time_factor(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else 0.0

    def to_dict(self, speedup: float, physics_dt_s: float) -> dict:
        lat = np.asarray(self.latencies_s, dtype=np.float64)
        steps = np.asarray(self.latency_steps, dtype=np.int64)
        return {"sim_s": self.sim_s, "wall_s": self.wall_s, "cpu_s": self.cpu_s, "steps": self.steps,
                "real_time_factor": self.real_time_factor,
                "sim_s_per_cpu_s": self.sim_s / self.cpu_s if self.cpu_s > 0 else None,
                "speedup": speedup if math.isfinite(speedup) else "max",
                "physics_dt_s": physics_dt_s, "lidar_packets": self.lidar_packets,
                "lidar_rotations": self.lidar_rotations, "setpoints_timed": int(lat.size),
                "latency_wall_ms_median": float(np.median(lat) * 1e3) if lat.size else None,
                "latency_wall_ms_max": float(lat.max() * 1e3) if lat.size else None,
                "latency_steps_median": float(np.median(steps)) if steps.size else None,
                "latency_steps_max": int(steps.max()) if steps.size else None,
                "latency_steps_over_1": int((steps > 1).sum())}


def spawn_on_ground(world, radius_m: float, seed: int, margin_m: float = 1.0, tries: int = 200) -> np.ndarray:
    """(3,) a free spot on the ground of ``world`` (the vehicle's centre at down = −radius), clear of
    everything but the ground by ``margin_m``: the scene's ``open_spawn_ne`` (a cleared plaza, the empty
    scene's centre) where it has one, else sampled in the air and checked by a sweep down to it."""
    open_ne = getattr(getattr(world, "scene", None), "open_spawn_ne", None)
    if open_ne is not None:
        ground = getattr(world.scene, "ground_down_m", None) or 0.0
        return np.array([open_ne[0], open_ne[1], ground - radius_m])
    rng = np.random.default_rng(seed)
    alt = radius_m + margin_m + 0.05
    for _ in range(tries):
        p = np.asarray(world.sample_spawn(rng, radius_m, altitude_m=(alt, alt), margin_m=margin_m), dtype=np.float64)
        ground = p.copy()
        ground[2] = -radius_m - 1e-3
        contact = world.sphere_sweep(p, ground, radius_m)
        if contact is None or (contact.point_ned[2] > -0.05 and contact.normal_ned[2] < -0.9):
            ground[2] = -radius_m
            return ground
    raise SitlError(f"no free spot on the ground for a vehicle of radius {radius_m} m after {tries} tries")


class Sitl:
    """One simulated vehicle answering MAVLink on UDP (see module doc).

    ``world``: a prepared :class:`sim.world.World` (default: built from ``cfg.scene`` and ``seed``).
    ``lidar``: stream VLP-16 packets (needs :mod:`sim.velodyne_tx`).
    """

    def __init__(self, cfg: Config, *, instance: int = 0, personality: Optional[str] = None,
                 speedup: float = 1.0, bind: Optional[str] = None, seed: Optional[int] = None,
                 lidar: bool = True, world=None, spawn_ned: Optional[np.ndarray] = None,
                 signing_key: Optional[bytes] = None, signing_state_file: Optional[str] = None):
        if not (speedup > 0):
            raise SitlError(f"speedup must be > 0 (math.inf: as fast as possible), got {speedup}")
        if not 0 <= instance <= 99:
            raise SitlError(f"instance must be in 0..99, got {instance}")
        self.cfg = cfg
        self.links: list[UdpLink] = []
        self.lidar = None
        self._own_world = False
        self.instance, self.speedup = instance, float(speedup)
        ap_cfg = copy.deepcopy(cfg.autopilot)
        if personality is not None:
            ap_cfg.personality = personality
        if bind is not None:
            ap_cfg.bind_address = bind
        self.personality = get_personality(ap_cfg.personality)
        self.seed = cfg.scene.seed if seed is None else int(seed)
        host = ap_cfg.bind_address
        state_file = signing_state_file
        if signing_key is None and ap_cfg.signing_key_file:
            signing_key = load_key(ap_cfg.signing_key_file)     # SigningKeyError (a ValueError) names the file
            if state_file is None:
                state_file = state_path(ap_cfg.signing_key_file, f"sim{instance}")
        self.signed = signing_key is not None
        # one signing system for both links: one replay table, one clock (persisted next to the key file)
        self.signing = SigningSystem(signing_key, state_file) if self.signed else None
        try:
            self.links.append(UdpLink("api", host, ap_cfg.api_listen_port + instance, ap_cfg.api_port + instance,
                                      signing_key=self.signing, link_id=0))
            self.links.append(UdpLink("gcs", host, ap_cfg.gcs_listen_port + instance, ap_cfg.gcs_port,
                                      signing_key=self.signing, link_id=1))
        except LinkError as e:
            self.close()
            raise SitlError(f"{e} (is another simulator running with --instance {instance}?)") from None
        try:
            self._build(cfg, ap_cfg, world, spawn_ned, host, lidar)
        except BaseException:
            self.close()
            raise

    def _build(self, cfg: Config, ap_cfg, world, spawn_ned, host: str, lidar: bool) -> None:
        self._own_world = world is None
        if world is None:
            from sim.scene import make_scene
            from sim.world import World
            world = World(make_scene(cfg.scene, self.seed), with_pybullet=cfg.lidar.backend == "pybullet")
        self.world = world
        veh_cfg = copy.deepcopy(cfg.vehicle)              # PARAM_SET changes this copy only
        start = spawn_on_ground(world, veh_cfg.radius_m, self.seed) if spawn_ned is None else np.asarray(spawn_ned, float)
        self.vehicle = Vehicle(veh_cfg, world, start)
        self.dt = 1.0 / veh_cfg.physics_hz
        warm = Vehicle(copy.deepcopy(veh_cfg), world, start)      # numba compiles (or loads) the vehicle and
        warm.set_position_target(start + np.array([0.1, 0.1, -0.5]))   # sweep kernels here, not in the loop
        warm.step(self.dt)
        self.autopilot = Autopilot(ap_cfg, self.personality, self.vehicle, self.vehicle.position_ned,
                                   self.links, self.instance)
        self.utc_at_boot_s = float(int(time.time()))      # whole seconds: GPS stamps and SYSTEM_TIME agree to the µs
        self.autopilot.utc_at_boot_s = self.utc_at_boot_s
        self.lidar = self._make_lidar(host) if lidar else None
        self._lidar_next = 0.0
        self.stats = SitlStats()

    def _make_lidar(self, host: str):
        try:
            from sim.velodyne_tx import load_kernels, make_streamer
        except ImportError:
            return None
        stream = make_streamer(self.cfg, self.world, self.vehicle, instance=self.instance, host=host, seed=self.seed,
                               utc_at_boot_s=self.utc_at_boot_s)
        load_kernels(self.cfg.lidar, self.world, self.vehicle.pose_at)   # here, not in the loop
        return stream

    @property
    def t(self) -> float:
        """Sim time, s since boot."""
        return self.autopilot.t

    # ------------------------------------------------------------------ loop
    def poll(self) -> int:
        """Handle every message waiting on the links; returns how many."""
        n, ap = 0, self.autopilot
        budget = ap.cfg.max_messages_per_step
        for link in self.links:
            refused = link.stats.refused
            for msg, arrival, sender in link.poll(budget):
                ap.handle(msg, link, arrival, sender)
                n += 1
            if link.signed:
                ap.note_refused(link, link.stats.refused - refused)
        if n:
            ap.flush_changes()
        return n

    def step(self, polled_wall_s: Optional[float] = None) -> None:
        """One physics step: mode logic, vehicle, crash/fence/battery, LIDAR, telemetry.
        ``polled_wall_s``: wall time (epoch) of the last socket read before it (for the latency figures)."""
        ap = self.autopilot
        ap.before_step()
        ap.step_started(time.time(), polled_wall_s)
        collision = self.vehicle.step(self.dt)
        ap.after_step(self.vehicle.time_s, collision, self.dt)
        if self.lidar is not None and ap.t >= self._lidar_next - 1e-9:
            self.lidar.advance(ap.t)
            self._lidar_next = ap.t + ap.cfg.lidar_send_period_s
        ap.flush_changes()
        ap.stream_all()
        self.stats.steps += 1

    def run(self, stop: Optional[threading.Event] = None, duration_s: Optional[float] = None) -> SitlStats:
        """Run until ``stop`` is set or ``duration_s`` sim seconds have passed; returns the stats."""
        stop = stop or threading.Event()
        socks = [link.sock for link in self.links]
        wall0, sim0, cpu0 = time.monotonic(), self.t, time.process_time()
        anchor_wall, anchor_sim = wall0, sim0
        end = math.inf if duration_s is None else self.t + duration_s
        paced = math.isfinite(self.speedup)
        while not stop.is_set() and self.t < end - 1e-9:
            due = anchor_wall + (self.t + self.dt - anchor_sim) / self.speedup if paced else 0.0
            while True:
                polled = time.time()
                self.poll()
                wait = due - time.monotonic()
                if wait <= 0 or stop.is_set():
                    break
                # then read again: a stamp taken after select() returned could postdate a datagram that
                # arrived since, and the latency figures count steps from the last read before each step
                select.select(socks, [], [], min(wait, 0.05))
            self.step(polled)
            if paced and time.monotonic() - due > 0.25:      # cannot keep up: re-anchor, do not race to catch up
                anchor_wall, anchor_sim = time.monotonic(), self.t
        self.stats.sim_s += self.t - sim0
        self.stats.wall_s += time.monotonic() - wall0
        self.stats.cpu_s += time.process_time() - cpu0
        self.stats.latencies_s = list(self.autopilot.latencies_s)
        self.stats.latency_steps = list(self.autopilot.latency_steps)
        if self.lidar is not None:
            self.stats.lidar_packets = getattr(self.lidar, "packets_sent", 0)
            self.stats.lidar_rotations = getattr(self.lidar, "rotations", 0)
        return self.stats

    def close(self) -> None:
        for link in self.links:
            link.close()
        if getattr(self, "signing", None) is not None:
            self.signing.close()                      # the signing timestamp, saved for the next start
        if self.lidar is not None and hasattr(self.lidar, "close"):
            self.lidar.close()
        world = getattr(self, "world", None)
        if self._own_world and hasattr(world, "close"):
            world.close()

    def __enter__(self) -> "Sitl":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class SitlThread:
    """A :class:`Sitl` running in a background thread (tests, notebooks): ``with SitlThread(sitl): ...``."""

    def __init__(self, sitl: Sitl):
        self.sitl = sitl
        self.stop_event = threading.Event()
        self.error: Optional[BaseException] = None
        self._thread = threading.Thread(target=self._main, name=f"sitl-{sitl.instance}", daemon=True)

    def _main(self) -> None:
        try:
            self.sitl.run(self.stop_event)
        except BaseException as e:           # surfaced by stop()
            self.error = e

    def start(self) -> "SitlThread":
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 10.0) -> None:
        """Stop the loop, close the sockets; re-raise what the loop died of, if anything."""
        self.stop_event.set()
        self._thread.join(timeout_s)
        self.sitl.close()
        if self.error is not None:
            raise self.error

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def __enter__(self) -> Sitl:
        self.start()
        return self.sitl

    def __exit__(self, *exc) -> None:
        self.stop()
