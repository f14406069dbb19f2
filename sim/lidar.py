"""The simulated spinning LIDAR: every ray cast from the vehicle pose at its own firing time.

The head is phase-locked to the sim clock (as a Velodyne locked to PPS with phase 0): firing sequence n
starts at ``t = n * pattern.firing_period_s`` with block azimuth ``n * azimuth_step`` (mod 2π), channel c
fires ``channel_time_offsets_s[c]`` later (see :mod:`mission.lidar.models`). :meth:`LidarSim.scan` casts
one full rotation, the ``sequences_per_rotation`` sequences that start at or after ``t0_s``; a scan that
starts at a multiple of ``1 / rotation_hz`` starts at azimuth 0 (what a receiver cutting rotations at 0
expects). A moving vehicle therefore gives a skewed scan, as a real sensor does.

Per return: the true range plus Gaussian noise (``range_noise_m``), dropped (NaN) when a dropout draw
hits (``dropout``) or the noisy range falls outside [min_range_m, max_range_m]. Intensity is the
calibrated reflectivity ``round(cfg.reflectivity · |cos θ|)`` clipped to 0..255, θ the angle between the
ray and the surface normal (a Lambertian surface of uniform albedo; 0 for no return). The random draws
come from one ``numpy`` generator seeded by ``seed``: the same seed and the same calls give the same scans.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Protocol

import numba
import numpy as np

from mission.config import LidarConfig
from mission.lidar.models import BeamPattern, beam_directions, beam_origins, beam_pattern, mount_transform

PoseFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
"""``pose_at(times_s (N,)) -> (positions_ned (N, 3), R_body_to_ned (N, 3, 3))``; (3,) and (3, 3) mean
the same pose for every time."""


class LidarError(ValueError):
    """Bad input to the simulated LIDAR (a non-finite or mis-shaped pose, a bad world answer)."""


class RayCaster(Protocol):
    """What the LIDAR needs of the world (``sim.world.World`` satisfies it)."""

    def cast(self, origins: np.ndarray, directions: np.ndarray, max_range_m: float,
             backend: str = "embree") -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) NED origins, (N, 3) unit directions -> (ranges (N,) float32, inf = no hit; normals (N, 3))."""


@dataclass
class Scan:
    """One rotation, N rays in firing order (sequence by sequence, channels in laser-id order).

    time_s: (N,) float64 sim time of each firing. channel: (N,) int16 laser id.
    azimuth_rad: (N,) float64 firing azimuth in the sensor frame (Velodyne sense, [0, 2π), without the
    channel's fixed azimuth offset). range_m: (N,) float32, NaN = no return. intensity: (N,) uint8.
    points_ned: (N, 3) float64 return positions, NaN rows for no return.
    sequence: (N,) int64 global firing-sequence index n (the sequence fires at n · firing_period_s).
    """
    time_s: np.ndarray
    channel: np.ndarray
    azimuth_rad: np.ndarray
    range_m: np.ndarray
    intensity: np.ndarray
    points_ned: np.ndarray
    sequence: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        """(N,) bool: the ray returned a point."""
        return np.isfinite(self.range_m)

    def points(self) -> np.ndarray:
        """(M, 3) float64 NED positions of the returns only, in scan order."""
        return np.compress(self.valid, self.points_ned, axis=0)      # 4x faster than boolean indexing

    def __len__(self) -> int:
        return int(self.time_s.shape[0])


@dataclass
class Returns:
    """What a packet stream needs of N rays (see :meth:`LidarSim.cast_returns`): (N,) int64 ``sequence``,
    (N,) int16 ``channel``, (N,) float32 ``range_m`` (NaN = no return), (N,) uint8 ``intensity``; the same
    arrays as the :class:`Scan` of those rays."""
    sequence: np.ndarray
    channel: np.ndarray
    range_m: np.ndarray
    intensity: np.ndarray

    def __len__(self) -> int:
        return int(self.sequence.shape[0])


def static_pose(position_ned, R_body_to_ned=None) -> PoseFn:
    """A ``pose_at`` for a vehicle at rest: the same (3,) position and (3, 3) attitude at every time."""
    p = np.asarray(position_ned, dtype=np.float64).reshape(3)
    R = np.eye(3) if R_body_to_ned is None else np.asarray(R_body_to_ned, dtype=np.float64).reshape(3, 3)
    return lambda times_s: (p, R)


def constant_velocity_pose(position_ned, velocity_ned_m_s, t_ref_s: float, R_body_to_ned=None) -> PoseFn:
    """A ``pose_at`` for straight flight: position_ned at t_ref_s, moving at velocity_ned_m_s, fixed attitude."""
    p = np.asarray(position_ned, dtype=np.float64).reshape(3)
    v = np.asarray(velocity_ned_m_s, dtype=np.float64).reshape(3)
    R = np.eye(3) if R_body_to_ned is None else np.asarray(R_body_to_ned, dtype=np.float64).reshape(3, 3)
    return lambda times_s: (p + (np.asarray(times_s)[:, None] - t_ref_s) * v, R)


class LidarSim:
    """A spinning LIDAR over a :class:`RayCaster` world: ``LidarSim(cfg, world, seed).scan(pose_at, t0_s)``."""

    def __init__(self, cfg: LidarConfig, world: RayCaster, seed: int | None = 0):
        self.cfg = cfg
        self.world = world
        self.pattern: BeamPattern = beam_pattern(cfg)          # validates channels, ranges, resolution
        self.R_sensor_to_body, self.offset_body = mount_transform(cfg)
        if not 0.0 <= cfg.dropout < 1.0 or not cfg.range_noise_m >= 0.0:
            raise LidarError(f"lidar: dropout must be in [0, 1) and range_noise_m ≥ 0, got {cfg.dropout}, {cfg.range_noise_m}")
        self._rng = np.random.default_rng(seed)
        pat = self.pattern
        self._n_seq = pat.sequences_per_rotation
        n_rot = 2.0 * math.pi / pat.azimuth_step_rad
        self._cyclic = abs(n_rot - round(n_rot)) < 1e-6        # the pattern repeats every rotation
        self._channel = np.arange(pat.channels, dtype=np.int16)
        self._layouts: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._scratch: np.ndarray | None = None                # (2, n, 3) see _ray_scratch
        self._spin = pat.spin_rad_s * pat.channel_time_offsets_s  # (C,) azimuth advance while firing
        if self._cyclic:  # firing azimuths, body-frame directions and emitters of one rotation
            self._table = self._beams(np.arange(self._n_seq))
            self._table2 = tuple(np.concatenate([a, a]) for a in self._table)   # any rotation is a slice

    def _beams(self, seq: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N,) firing azimuths, (N, 3) body-frame directions and (N, 3) body-frame emitter positions."""
        pat = self.pattern
        block_az = (seq.astype(np.float64) * pat.azimuth_step_rad) % (2.0 * math.pi)
        az = (block_az[:, None] + self._spin[None, :]).ravel() % (2.0 * math.pi)
        beam_az = az + np.tile(pat.azimuth_offsets_rad, len(seq))
        el = np.tile(pat.elevations_rad, len(seq))
        d = beam_directions(el, beam_az) @ self.R_sensor_to_body.T
        o = beam_origins(np.tile(pat.vertical_offsets_m, len(seq))) @ self.R_sensor_to_body.T
        return az, np.ascontiguousarray(d), np.ascontiguousarray(o + self.offset_body)

    def first_sequence(self, t0_s: float) -> int:
        """Index n of the first firing sequence at or after sim time t0_s."""
        return int(math.ceil(t0_s / self.pattern.firing_period_s - 1e-6))

    def scan(self, pose_at: PoseFn, t0_s: float, pose_samples: str = "ray") -> Scan:
        """Cast one full rotation starting at sim time ``t0_s``; see :class:`Scan` for the arrays (N = points_per_rotation).

        ``pose_samples``: "ray" calls ``pose_at`` with every ray's own time; "sequence" calls it at the
        firing-sequence boundaries only (16× fewer for a VLP-16) and interpolates position and attitude
        linearly to each ray's time: the same to ~1e-9 for any pose that is smooth over one sequence
        (55 µs), such as a vehicle's interpolated trajectory.
        """
        if not math.isfinite(t0_s) or t0_s < 0:
            raise LidarError(f"scan: t0_s must be a finite time ≥ 0 s, got {t0_s}")
        return self.cast_sequences(pose_at, self.first_sequence(t0_s), self._n_seq, pose_samples)

    def cast_sequences(self, pose_at: PoseFn, n0: int, count: int, pose_samples: str = "ray") -> Scan:
        """Cast the ``count`` firing sequences n0, n0+1, ... (N = count × channels rays); a stream's building block."""
        return self._cast(pose_at, n0, count, pose_samples, True)

    def cast_returns(self, pose_at: PoseFn, n0: int, count: int) -> Returns:
        """:meth:`cast_sequences` with ``pose_samples="sequence"`` reduced to what Velodyne packets carry:
        the same ranges and intensities (and the same random draws), without the per-ray times, azimuths
        and points that a packet stream does not send (less to compute and write per ray)."""
        return self._cast(pose_at, n0, count, "sequence", False)

    def _cast(self, pose_at: PoseFn, n0: int, count: int, pose_samples: str, full: bool):
        if n0 < 0 or count < 0:
            raise LidarError(f"cast_sequences: need n0 ≥ 0 and count ≥ 0, got {n0}, {count}")
        if pose_samples not in ("ray", "sequence"):
            raise LidarError(f"pose_samples must be 'ray' or 'sequence', got {pose_samples!r}")
        pat, cfg = self.pattern, self.cfg
        seq = np.arange(n0, n0 + count, dtype=np.int64)
        t_seq = seq * pat.firing_period_s
        rep, offsets, channels = self._layout(count)
        ray_seq = rep + n0                                   # == np.repeat(seq, channels)
        lean = not full and count > 0 and cfg.backend == "embree" and hasattr(self.world, "cast_packed")
        times = None if lean else ray_seq * pat.firing_period_s + offsets   # the floats of repeat(t_seq) + tile(offsets)
        az, d_body, o_body = self._beam_rows(n0, count, seq, lean)
        if count == 0:
            if not full:
                return Returns(np.zeros(0, np.int64), np.zeros(0, np.int16), np.zeros(0, np.float32), np.zeros(0, np.uint8))
            return Scan(times, np.zeros(0, np.int16), az, np.zeros(0, np.float32), np.zeros(0, np.uint8),
                        np.zeros((0, 3)), np.zeros(0, np.int64))
        packed, dirs = False, None
        if pose_samples == "sequence":
            t_q = np.append(t_seq, t_seq[-1] + pat.firing_period_s)
            pos, R = self._pose(pose_at, t_q)
            if pos.ndim == 1 and R.ndim == 2:
                dirs, origins = _rays_ned(d_body, o_body, R.reshape(1, 3, 3), pos.reshape(1, 3))
            else:
                pos = np.ascontiguousarray(np.broadcast_to(pos, (count + 1, 3)))
                R = np.ascontiguousarray(np.broadcast_to(R, (count + 1, 3, 3)))
                frac = pat.channel_time_offsets_s / pat.firing_period_s
                packed = cfg.backend == "embree" and hasattr(self.world, "cast_packed")
                if packed:        # one pass writes the float64 rays and the float32 (N, 6) buffer
                    buf = self.world.ray_buffer(d_body.shape[0])
                    dirs, origins = self._ray_scratch(d_body.shape[0])
                    norm_err = _rays_ned_interp_packed(d_body, o_body[:pat.channels], R, pos, frac, buf,
                                                        dirs, origins, full)   # lean: no float64 origins
        else:
            pos, R = self._pose(pose_at, times)
            dirs, origins = _rays_ned(d_body, o_body, R.reshape(-1, 3, 3), pos.reshape(-1, 3))
        sigma = cfg.range_noise_m
        if packed:
            hit_r, normals = self.world.cast_packed(buf, cfg.max_range_m + 5.0 * sigma, norm_error=norm_err)
        else:
            if pose_samples == "sequence" and dirs is None:
                dirs, origins = _rays_ned_interp(d_body, o_body, R, pos, pat.channel_time_offsets_s / pat.firing_period_s)
            hit_r, normals = self.world.cast(origins, dirs, cfg.max_range_m + 5.0 * sigma, backend=cfg.backend)
        hit_r = np.ascontiguousarray(hit_r, dtype=np.float32).reshape(-1)
        normals = np.ascontiguousarray(normals, dtype=np.float32)
        if hit_r.shape != ray_seq.shape or normals.shape != dirs.shape:
            raise LidarError(f"world.cast returned shapes {hit_r.shape} and {normals.shape}, expected "
                             f"{ray_seq.shape} and {dirs.shape}")
        noise = _EMPTY
        if sigma > 0:
            noise = self._rng.standard_normal(hit_r.shape)
            noise *= sigma                                   # in place: the same floats as sigma * draw
        keep_u = self._rng.random(hit_r.shape) if cfg.dropout > 0 else _EMPTY
        r, inten, points = _returns(hit_r, normals, dirs, origins, noise, keep_u, float(cfg.dropout),
                                    float(cfg.min_range_m), float(cfg.max_range_m), float(cfg.reflectivity), full)
        if not full:
            return Returns(ray_seq, channels.copy(), r, inten)
        return Scan(time_s=times, channel=channels.copy(), azimuth_rad=az, range_m=r,
                    intensity=inten, points_ned=points, sequence=ray_seq)

    def _beam_rows(self, n0: int, count: int, seq: np.ndarray, lean: bool):
        """(N,) azimuths, (N, 3) body-frame directions and origins of the rays of sequences ``seq``."""
        pat = self.pattern
        if self._cyclic and count <= self._n_seq:     # a slice of the doubled table: views, no copies
            k, m = (n0 % self._n_seq) * pat.channels, count * pat.channels
            az, d_body, o_body = self._table2[0][k:k + m], self._table2[1][k:k + m], self._table2[2][k:k + m]
            if not lean:
                az = az.copy()
        elif self._cyclic:
            idx = ((seq % self._n_seq)[:, None] * pat.channels + np.arange(pat.channels)).ravel()
            az, d_body, o_body = (a[idx] for a in self._table)
        else:
            az, d_body, o_body = self._beams(seq)
        return az, d_body, o_body

    def _layout(self, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For ``count`` sequences (N = count × channels rays), cached: (N,) int64 sequence index within
        the batch, (N,) float64 channel firing offsets in s, (N,) int16 channel ids (firing order)."""
        lay = self._layouts.get(count)
        if lay is None:
            c = self.pattern.channels
            lay = (np.repeat(np.arange(count, dtype=np.int64), c),
                   np.tile(self.pattern.channel_time_offsets_s, count), np.tile(self._channel[:c], count))
            if len(self._layouts) < 8:                       # a stream uses one or two batch sizes
                self._layouts[count] = lay
        return lay

    def _ray_scratch(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) float64 NED direction and origin scratch arrays, reused call to call (they never leave
        :meth:`cast_sequences`): fresh ones would page-fault on every call."""
        buf = self._scratch
        if buf is None or buf.shape[1] < n:
            buf = self._scratch = np.empty((2, max(n, 1024), 3))
        return buf[0, :n], buf[1, :n]

    @staticmethod
    def _pose(pose_at: PoseFn, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        try:
            pos, R = pose_at(times)
        except (TypeError, ValueError) as e:
            raise LidarError(f"pose_at(times) must return (positions_ned, R_body_to_ned): {e}") from e
        pos = np.asarray(pos, dtype=np.float64)
        R = np.asarray(R, dtype=np.float64)
        n = times.shape[0]
        if pos.shape not in ((3,), (n, 3)) or R.shape not in ((3, 3), (n, 3, 3)):
            raise LidarError(f"pose_at returned shapes {pos.shape} and {R.shape}; expected (3,) or ({n}, 3) "
                             f"positions and (3, 3) or ({n}, 3, 3) rotations")
        if not (np.isfinite(pos).all() and np.isfinite(R).all()):
            bad = "position" if not np.isfinite(pos).all() else "attitude"
            raise LidarError(f"pose_at returned a non-finite (NaN or inf) {bad}; cannot cast rays from it")
        return pos, R


_EMPTY = np.zeros(0)


@numba.njit(cache=True, nogil=True)
def _rays_ned(d_body, o_body, R, pos):  # pragma: no cover - compiled
    """(N, 3) NED unit directions and ray origins: R d_body and pos + R o_body; R is (1 or N, 3, 3), pos (1 or N, 3)."""
    n = d_body.shape[0]
    dirs = np.empty((n, 3))
    orig = np.empty((n, 3))
    many_r, many_p = R.shape[0] > 1, pos.shape[0] > 1
    for i in range(n):
        ri = i if many_r else 0
        pi = i if many_p else 0
        x, y, z = d_body[i, 0], d_body[i, 1], d_body[i, 2]
        u, v, w = o_body[i, 0], o_body[i, 1], o_body[i, 2]
        for a in range(3):
            r0, r1, r2 = R[ri, a, 0], R[ri, a, 1], R[ri, a, 2]
            dirs[i, a] = r0 * x + r1 * y + r2 * z
            orig[i, a] = pos[pi, a] + r0 * u + r1 * v + r2 * w
    return dirs, orig


@numba.njit(cache=True, nogil=True)
def _rays_ned_interp(d_body, o_body, R, pos, frac):  # pragma: no cover - compiled
    """As :func:`_rays_ned` with R (S+1, 3, 3) and pos (S+1, 3) at the S sequence boundaries and the
    next one; channel c of sequence k uses the pose interpolated at fraction frac[c] of the sequence."""
    n = d_body.shape[0]
    c_n = frac.shape[0]
    dirs = np.empty((n, 3))
    orig = np.empty((n, 3))
    for i in range(n):
        k = i // c_n
        f = frac[i % c_n]
        x, y, z = d_body[i, 0], d_body[i, 1], d_body[i, 2]
        u, v, w = o_body[i, 0], o_body[i, 1], o_body[i, 2]
        for a in range(3):
            r0 = R[k, a, 0] + f * (R[k + 1, a, 0] - R[k, a, 0])
            r1 = R[k, a, 1] + f * (R[k + 1, a, 1] - R[k, a, 1])
            r2 = R[k, a, 2] + f * (R[k + 1, a, 2] - R[k, a, 2])
            dirs[i, a] = r0 * x + r1 * y + r2 * z
            orig[i, a] = pos[k, a] + f * (pos[k + 1, a] - pos[k, a]) + r0 * u + r1 * v + r2 * w
        s = 1.0 / math.sqrt(dirs[i, 0] ** 2 + dirs[i, 1] ** 2 + dirs[i, 2] ** 2)
        for a in range(3):
            dirs[i, a] *= s
    return dirs, orig


@numba.njit(cache=True, nogil=True)
def _rays_ned_interp_packed(d_body, o_chan, R, pos, frac, out, dirs, orig, write_orig):  # pragma: no cover
    """:func:`_rays_ned_interp` in one pass that writes the float64 (N, 3) directions ``dirs`` and origins
    ``orig`` and also ``out`` (N, 6) float32 [origin, direction] (the raycaster's ray buffer); returns
    the largest |‖d‖² - 1| of the directions (NaN if any is not finite), as :func:`sim.scenes.rays.pack_rays`.
    ``o_chan`` (C, 3): the body-frame emitter of each channel (the same in every sequence). ``write_orig``
    False: ``orig`` is left as it was (``out`` holds the origins, in float32)."""
    c_n = frac.shape[0]
    n_seq = d_body.shape[0] // c_n
    worst = 0.0
    for k in range(n_seq):
        a00,a01,a02,a10,a11,a12,a20,a21,a22 = R[k,0,0],R[k,0,1],R[k,0,2],R[k,1,0],R[k,1,1],R[k,1,2],R[k,2,0],R[k,2,1],R[k,2,2]
        b00,b01,b02,b10,b11,b12,b20,b21,b22 = (R[k+1,0,0]-a00,R[k+1,0,1]-a01,R[k+1,0,2]-a02,
                                               R[k+1,1,0]-a10,R[k+1,1,1]-a11,R[k+1,1,2]-a12,
                                               R[k+1,2,0]-a20,R[k+1,2,1]-a21,R[k+1,2,2]-a22)
        p0, p1, p2 = pos[k, 0], pos[k, 1], pos[k, 2]
        q0, q1, q2 = pos[k + 1, 0] - p0, pos[k + 1, 1] - p1, pos[k + 1, 2] - p2
        for c in range(c_n):
            i = k * c_n + c
            f = frac[c]
            x, y, z = d_body[i, 0], d_body[i, 1], d_body[i, 2]
            u, v, w = o_chan[c, 0], o_chan[c, 1], o_chan[c, 2]
            r00 = a00 + f * b00
            r01 = a01 + f * b01
            r02 = a02 + f * b02
            r10 = a10 + f * b10
            r11 = a11 + f * b11
            r12 = a12 + f * b12
            r20 = a20 + f * b20
            r21 = a21 + f * b21
            r22 = a22 + f * b22
            d0 = r00 * x + r01 * y + r02 * z
            d1 = r10 * x + r11 * y + r12 * z
            d2 = r20 * x + r21 * y + r22 * z
            o0 = p0 + f * q0 + r00 * u + r01 * v + r02 * w
            o1 = p1 + f * q1 + r10 * u + r11 * v + r12 * w
            o2 = p2 + f * q2 + r20 * u + r21 * v + r22 * w
            s = 1.0 / math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            d0 *= s
            d1 *= s
            d2 *= s
            dirs[i, 0] = d0
            dirs[i, 1] = d1
            dirs[i, 2] = d2
            if write_orig:
                orig[i, 0] = o0
                orig[i, 1] = o1
                orig[i, 2] = o2
            out[i, 0] = o0
            out[i, 1] = o1
            out[i, 2] = o2
            out[i, 3] = d0
            out[i, 4] = d1
            out[i, 5] = d2
            err = abs(d0 * d0 + d1 * d1 + d2 * d2 - 1.0)
            if not err <= worst:
                worst = err
    return worst


@numba.njit(cache=True, nogil=True)
def _returns(hit_r, normals, dirs, orig, noise, keep_u, dropout, r_min, r_max, reflectivity,
             want_points):  # pragma: no cover - compiled
    """Noisy ranges (N,) float32 (NaN = none), intensities (N,) uint8 and (N, 3) points (NaN rows; (0, 3)
    and ``orig`` unread when not ``want_points``)."""
    n = hit_r.shape[0]
    rng = np.empty(n, dtype=np.float32)
    inten = np.zeros(n, dtype=np.uint8)
    pts = np.empty((n if want_points else 0, 3))
    has_noise, has_drop = noise.shape[0] > 0, keep_u.shape[0] > 0
    for i in range(n):
        r = np.float64(hit_r[i])
        if has_noise:
            r += noise[i]
        ok = np.isfinite(r) and r >= r_min and r <= r_max
        if has_drop and keep_u[i] < dropout:
            ok = False
        if ok:
            c = abs(dirs[i, 0] * normals[i, 0] + dirs[i, 1] * normals[i, 1] + dirs[i, 2] * normals[i, 2])
            v = np.rint(reflectivity * min(c, 1.0))
            inten[i] = np.uint8(min(max(v, 0.0), 255.0))
            rng[i] = r
            if want_points:
                for a in range(3):
                    pts[i, a] = orig[i, a] + r * dirs[i, a]
        else:
            rng[i] = np.nan
            if want_points:
                pts[i, 0] = np.nan
                pts[i, 1] = np.nan
                pts[i, 2] = np.nan
    return rng, inten, pts


class TableCaster:
    """A stand-in world for timing the LIDAR alone: every ray hits at 20 m, normal up (no raycast cost)."""

    def cast(self, origins, directions, max_range_m, backend="embree"):
        n = len(origins)
        if getattr(self, "_n", -1) != n:
            self._n, self._r = n, np.full(n, 20.0, np.float32)
            self._nrm = np.tile(np.array([[0.0, 0.0, -1.0]], np.float32), (n, 1))
        return self._r, self._nrm
