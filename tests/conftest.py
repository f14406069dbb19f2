"""Shared fixtures: simulator instances that cannot collide, simulators per personality, tiny configs.

Ports. ``aerolidar sim --instance i`` listens on 14580+i (API) and 18570+i (GCS), streams to 14540+i and
sends LIDAR packets to 2368+i, so instances i and i+40 share a port (14540+(i+40) = 14580+i) and 10 would
stream to the ground-station port 14550. :class:`InstanceAllocator` hands out instances from
:data:`INSTANCE_POOL` (no two 40 apart, none equal to 10), each held by an exclusive ``flock`` on
``$TMPDIR/aerolidar-test-instances/<i>.lock`` for as long as a test uses it, and only when all four of its
ports can be bound right now: concurrent pytest runs on one machine (two checkouts, a CI run beside a
developer's) never get the same instance, and a port taken by another program is skipped, not fought over.

Fixtures:
* ``sim_instance`` -- an instance number for one test (its simulator, in-process or a subprocess).
* ``gcs_port`` -- :func:`gcs_port_for` of the test's ``sim_instance`` (a simulator of the fixtures below has
  its own as ``sim.gcs_port``).
* ``instances`` -- the session's allocator, for module-scoped fixtures (``instances.claim()``).
* ``px4_sim`` / ``ardupilot_sim`` -- a ready ``aerolidar sim`` subprocess (:class:`sim.launcher.SimProcess`)
  for the test module, started once. A module tunes it with ``PX4_SIM_ARGS`` / ``ARDUPILOT_SIM_ARGS`` (extra
  command-line arguments; ``{gcs_port}`` in them becomes :func:`gcs_port_for`) and ``SIM_SPEEDUP``; the
  fixture yields the SimProcess (``.instance``, ``.api_address``, ``.lidar_address``, ``.gcs_port``, ``.lines``).
* ``simulator`` -- a factory of simulators for one ``with`` block on an instance of their own:
  ``with simulator("--personality", "ardupilot", speedup=4) as sim: ...`` (a ready SimProcess, stopped after).
* ``sitl_link`` -- a factory of in-process simulators (:class:`sim.sitl.Sitl` on ``sim_instance``) with a
  :class:`mission.mavlink.client.MavLink` on their API stream that has telemetry and SYSTEM_TIME:
  ``with sitl_link(cfg, speedup=2.0) as s: drv = s.lidar_driver(url)`` (:class:`SitlLink`; closed after).
* ``tiny_config`` -- a factory of tiny training configs: ``tiny_config(tmp_path, "train.total_steps=40")``.
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import functools
import os
import pathlib
import socket
import sys
import tempfile

import pytest

# Ray in tests stays on loopback (without this a local Ray binds its services to the host's own interface
# address) and reports no usage statistics: set before any test imports ray.
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")

ROOT = pathlib.Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

# 11-39 and 80-99 (`aerolidar sim` takes 0..99): no two are 40 apart (11+40..39+40 and 80-40..99-40 are outside).
INSTANCE_POOL = tuple(range(11, 40)) + tuple(range(80, 100))


def instance_ports(i: int) -> tuple[int, ...]:
    """The UDP ports instance ``i`` uses on 127.0.0.1: API stream/listen, GCS listen, LIDAR."""
    return 14540 + i, 14580 + i, 18570 + i, 2368 + i


def gcs_port_for(i: int) -> int:
    """A port for instance ``i``'s ground-station stream that is not 14550 (shared by every instance) and
    no instance's port: 14700 + i. In simulator arguments, ``{gcs_port}`` stands for it."""
    return 14700 + i


def _ports_free(ports) -> bool:
    for port in ports:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        finally:
            s.close()
    return True


class InstanceAllocator:
    """Simulator instance numbers for tests, exclusive across processes (see the module docstring)."""

    def __init__(self, lock_dir: str | os.PathLike | None = None):
        self.lock_dir = pathlib.Path(lock_dir or pathlib.Path(tempfile.gettempdir()) / "aerolidar-test-instances")
        self.lock_dir.mkdir(parents=True, exist_ok=True)
        self._held: dict[int, int] = {}                   # instance -> open lock file descriptor

    def claim(self, among=INSTANCE_POOL) -> int:
        """The first free instance of the pool (or of ``among``, part of it), held until :meth:`release`."""
        for i in among:
            if i in self._held:
                continue
            fd = os.open(self.lock_dir / f"{i}.lock", os.O_CREAT | os.O_RDWR, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                os.close(fd)
                if e.errno in (errno.EAGAIN, errno.EACCES):
                    continue
                raise
            if not _ports_free(instance_ports(i)):
                os.close(fd)                              # closing drops the lock
                continue
            self._held[i] = fd
            return i
        raise RuntimeError(f"no free simulator instance in {INSTANCE_POOL[0]}..{INSTANCE_POOL[-1]}: "
                           f"{len(self._held)} held by this run, the rest busy")

    def release(self, i: int) -> None:
        fd = self._held.pop(i, None)
        if fd is not None:
            os.close(fd)


_ALLOCATOR = InstanceAllocator()


@pytest.fixture(scope="session")
def instances() -> InstanceAllocator:
    return _ALLOCATOR


@pytest.fixture
def sim_instance(instances):
    i = instances.claim()
    yield i
    instances.release(i)


@pytest.fixture
def px4_sitl_instance(instances):
    """An instance in 11-19, for a real PX4 SITL run as instance (this − 10): PX4 sends instance i's API link
    to 14540 + i only for i ≤ 9, and ports 14541-14549, 14571-14579, 18571-18579 are no allocated instance's."""
    i = instances.claim(range(11, 20))
    yield i
    instances.release(i)


@pytest.fixture
def gcs_port(sim_instance) -> int:
    """The ground-station port of ``sim_instance`` (:func:`gcs_port_for`)."""
    return gcs_port_for(sim_instance)


class SitlLink:
    """An in-process simulator running in its thread and a MavLink on its API stream (see ``sitl_link``)."""

    #: the streams asked for: ATTITUDE (30) and LOCAL_POSITION_NED (32) at 50 Hz, SYSTEM_TIME (2) at 2 Hz
    STREAMS = {32: 50.0, 30: 50.0, 2: 2.0}

    def __init__(self, sitl, link):
        self.sitl, self.link, self.cfg = sitl, link, sitl.cfg
        self.drivers: list = []

    @property
    def lidar_port(self) -> int:
        """Where the simulator sends its LIDAR packets: lidar.port + instance."""
        return self.cfg.lidar.port + self.sitl.instance

    def lidar_driver(self, url: str):
        """``LidarDriver.for_link(url, ...)`` of the simulator's LIDAR config and this link, closed with it."""
        from mission.lidar.driver import LidarDriver
        from mission.lidar.models import beam_pattern
        drv = LidarDriver.for_link(url, beam_pattern(self.cfg.lidar), self.cfg.lidar, self.link)
        self.drivers.append(drv)
        return drv


@contextlib.contextmanager
def _sitl_link(instance: int, cfg, speedup: float = 2.0):
    from mission.mavlink.client import MavLink
    from sim.sitl import Sitl, SitlThread
    sitl = Sitl(cfg, instance=instance, speedup=speedup)
    link = handle = None
    try:
        with SitlThread(sitl):
            link = MavLink(f"udpin:127.0.0.1:{cfg.autopilot.api_port + instance}")
            link.wait_heartbeat(10)
            link.request_streams(SitlLink.STREAMS)
            link.wait_until(lambda: len(link.clock_samples()) > 5 and link.state.unix_minus_boot_s is not None,
                            10, "telemetry and SYSTEM_TIME")
            handle = SitlLink(sitl, link)
            yield handle
    finally:                                          # after the simulator's thread: drivers, then the link
        for c in (*(handle.drivers if handle is not None else ()), link):
            if c is not None:
                c.close()


@pytest.fixture
def sitl_link(sim_instance):
    """``with sitl_link(cfg, speedup=2.0) as s:`` -- ``Sitl(cfg)`` on ``sim_instance`` in its thread and
    ``s.link`` with telemetry and SYSTEM_TIME; ``s.lidar_driver(url)`` for a driver on that link."""
    return functools.partial(_sitl_link, sim_instance)


@contextlib.contextmanager
def _simulator(instances: InstanceAllocator, *args: str, speedup: float = 4, ready_timeout_s: float = 120.0):
    from sim.launcher import SimProcess
    i = instances.claim()
    sim = SimProcess(i, speedup, [a.replace("{gcs_port}", str(gcs_port_for(i))) for a in args])
    sim.gcs_port = gcs_port_for(i)
    try:
        sim.start().wait_ready(ready_timeout_s)
        yield sim
    finally:
        sim.stop()
        instances.release(i)


@pytest.fixture
def simulator(instances):
    """``with simulator(*args, speedup=4) as sim:`` -- a ready ``aerolidar sim`` on an instance of its own."""
    return functools.partial(_simulator, instances)


def _module_sim(request, instances, personality: str):
    extra = tuple(getattr(request.module, f"{personality.upper()}_SIM_ARGS", ()))
    speedup = getattr(request.module, "SIM_SPEEDUP", 4)
    with _simulator(instances, "--personality", personality, *extra, speedup=speedup) as sim:
        yield sim


@pytest.fixture(scope="module")
def px4_sim(request, instances):
    yield from _module_sim(request, instances, "px4")


@pytest.fixture(scope="module")
def ardupilot_sim(request, instances):
    yield from _module_sim(request, instances, "ardupilot")


# a few hundred env steps of a small network in a small town: training code paths in seconds
TINY_CONFIG = """base: {base}
scene: {{size_m: 60.0, block_m: 30.0, tree_density: 0.0, pole_spacing_m: 0.0}}
lidar: {{model: custom, elevations_deg: [-30.0, -15.0, 0.0, 15.0], azimuth_resolution_deg: 6.0}}
perception: {{n_rows: 8, m_cols: 4, delta_ob_m: 1.0}}
mdp: {{max_steps: 8}}
env: {{new_scene_per_episode: false, coverage_spacing_m: 2.0, coverage_cell_m: 2.0}}
train: {{total_steps: 200, buffer_size: 300, batch_size: 16, learning_starts: 16, conv_channels: [8, 8],
         hidden_units: 32, checkpoint_every_steps: 60, log_every_steps: 20, epsilon_decay_steps: 100}}
"""


def make_tiny_config(folder, *overrides: str):
    """A tiny training config written to ``folder/tiny.yaml`` (a base of configs/default.yaml) and loaded."""
    from mission.config import CONFIG_DIR, load_config
    path = pathlib.Path(folder) / "tiny.yaml"
    path.write_text(TINY_CONFIG.format(base=CONFIG_DIR / "default.yaml"))
    return load_config(path, list(overrides))


@pytest.fixture(scope="session")
def tiny_config():
    """Factory ``tiny_config(folder, *overrides) -> Config``: a network and env small enough for seconds."""
    return make_tiny_config
