"""Time-stamped vehicle pose, interpolated at any instant (for registering each LIDAR return).

Positions come from LOCAL_POSITION_NED (NED metres, m/s), attitudes from ATTITUDE (roll, pitch, yaw
in radians: body FRD → local NED as R = Rz(yaw)·Ry(pitch)·Rx(roll)), both stamped with the autopilot's
``time_boot_ms`` converted to seconds. :meth:`PoseBuffer.position_at` interpolates linearly and, past
the newest sample, extrapolates with the newest velocity; :meth:`PoseBuffer.rotation_at` uses
spherical linear interpolation and holds the newest attitude past the end. Thread-safe: the MAVLink
receiver adds while the mission loop reads. Quaternions are (x, y, z, w), scalar last as in scipy's
``Rotation.as_quat``; plain numpy (the tests check it against scipy), so the flight path needs no scipy.
"""
from __future__ import annotations

import bisect
import threading

import numpy as np


def euler_to_quat(rpy_rad: np.ndarray) -> np.ndarray:
    """(K, 4) unit quaternions (x, y, z, w) of (K, 3) roll, pitch, yaw: q = q_z(yaw)·q_y(pitch)·q_x(roll)."""
    half = 0.5 * np.asarray(rpy_rad, dtype=np.float64).reshape(-1, 3)
    c, s = np.cos(half), np.sin(half)
    cr, cp, cy = c[:, 0], c[:, 1], c[:, 2]
    sr, sp, sy = s[:, 0], s[:, 1], s[:, 2]
    return np.stack([sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy,
                     cr * cp * cy + sr * sp * sy], axis=1)


class NoPoseError(RuntimeError):
    """No pose sample covers the time asked for."""


class PoseBuffer:
    """Holds the last ``history_s`` seconds of position and attitude samples."""

    def __init__(self, history_s: float = 10.0):
        self.history_s = float(history_s)
        self._lock = threading.Lock()
        self._pt: list[float] = []
        self._pos: list[np.ndarray] = []
        self._vel: list[np.ndarray] = []
        self._at: list[float] = []
        self._att: list[np.ndarray] = []      # (3,) roll, pitch, yaw

    # -- input --------------------------------------------------------------------------------------
    def add_position(self, time_s: float, position_ned, velocity_ned=(0.0, 0.0, 0.0)) -> None:
        with self._lock:
            if self._pt and time_s <= self._pt[-1]:
                if time_s == self._pt[-1]:
                    return
                self._pt.clear()    # clock went back: a reboot
                self._pos.clear()
                self._vel.clear()
            self._pt.append(float(time_s))
            self._pos.append(np.asarray(position_ned, dtype=np.float64).reshape(3))
            self._vel.append(np.asarray(velocity_ned, dtype=np.float64).reshape(3))
            self._trim(self._pt, self._pos, self._vel)

    def add_attitude(self, time_s: float, roll_rad: float, pitch_rad: float, yaw_rad: float) -> None:
        with self._lock:
            if self._at and time_s <= self._at[-1]:
                if time_s == self._at[-1]:
                    return
                self._at.clear()
                self._att.clear()
            self._at.append(float(time_s))
            self._att.append(np.array([roll_rad, pitch_rad, yaw_rad], dtype=np.float64))
            self._trim(self._at, self._att)

    def _trim(self, times: list, *series: list) -> None:
        cut = bisect.bisect_left(times, times[-1] - self.history_s)
        if cut > 0 and len(times) > 2:
            cut = min(cut, len(times) - 2)
            del times[:cut]
            for s in series:
                del s[:cut]

    # -- queries ------------------------------------------------------------------------------------
    @property
    def latest_time_s(self) -> float:
        """Time of the newest sample present in both series (−inf when either is empty)."""
        with self._lock:
            if not self._pt or not self._at:
                return float("-inf")
            return min(self._pt[-1], self._at[-1])

    def latest(self) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        """(time_s, position (3,), velocity (3,), rpy (3,)) of the newest samples."""
        with self._lock:
            if not self._pt or not self._at:
                raise NoPoseError("no LOCAL_POSITION_NED and ATTITUDE received yet")
            return self._pt[-1], self._pos[-1].copy(), self._vel[-1].copy(), self._att[-1].copy()

    def recent(self, seconds: float) -> tuple[np.ndarray, ...]:
        """The samples of the last ``seconds`` before the newest one: ``(position times (P,), positions
        (P, 3) NED, velocities (P, 3) NED, attitude times (A,), rpy (A, 3))``."""
        with self._lock:
            lo = bisect.bisect_left(self._pt, self._pt[-1] - seconds) if self._pt else 0
            la = bisect.bisect_left(self._at, self._at[-1] - seconds) if self._at else 0
            return (np.array(self._pt[lo:]), np.array(self._pos[lo:]).reshape(-1, 3),
                    np.array(self._vel[lo:]).reshape(-1, 3), np.array(self._at[la:]),
                    np.array(self._att[la:]).reshape(-1, 3))

    def position_at(self, times_s: np.ndarray) -> np.ndarray:
        """(N, 3) NED position at each of the (N,) times."""
        t = np.asarray(times_s, dtype=np.float64).reshape(-1)
        with self._lock:
            if not self._pt:
                raise NoPoseError("no LOCAL_POSITION_NED received yet")
            lo, hi = _span(self._pt, t, 1) if len(t) else (0, len(self._pt))   # same interpolation, fewer samples
            pt = np.array(self._pt[lo:hi])
            pos = np.array(self._pos[lo:hi])
            last_t, last_pos = self._pt[-1], self._pos[-1].copy()
            v_last = self._vel[-1].copy()
        if len(pt) == 1:
            out = np.repeat(pos[:1], len(t), axis=0)
        else:
            out = np.stack([np.interp(t, pt, pos[:, k]) for k in range(3)], axis=1)
        late = t > last_t
        if late.any():
            out[late] = last_pos + (t[late] - last_t)[:, None] * v_last
        return out

    def _quats_at(self, t: np.ndarray) -> np.ndarray:
        with self._lock:
            if not self._at:
                raise NoPoseError("no ATTITUDE received yet")
            lo, hi = _span(self._at, t, 2) if len(t) else (0, len(self._at))
            at = np.array(self._at[lo:hi])
            att = np.array(self._att[lo:hi])
        quats = euler_to_quat(att)                                       # (K, 4) x, y, z, w
        if len(at) == 1:
            return np.repeat(quats[:1], len(t), axis=0)
        return _slerp(at, quats, t)

    def rotation_at(self, times_s: np.ndarray) -> np.ndarray:
        """(N, 3, 3) body → NED rotation at each of the (N,) times."""
        return _quat_to_matrix(self._quats_at(np.asarray(times_s, dtype=np.float64).reshape(-1)))

    def transform_at(self, times_s: np.ndarray, vectors: np.ndarray) -> np.ndarray:
        """(N, 3) body vectors into local NED with the pose at each of the (N,) times:
        ``rotate_at(t, v) + position_at(t)`` in one compiled pass (``register_deskew`` in
        mission/perception/_kernels.c, the same operations; it releases the GIL), on one snapshot of the
        samples. About 4× faster than the numpy path (13k returns: 3.2 → 0.8 ms here); the LIDAR thread
        registers each scan's tail with it while the controller waits for the scan."""
        from mission.perception._clib import lib_nogil, ptr
        t = np.ascontiguousarray(times_s, dtype=np.float64).reshape(-1)
        v = np.ascontiguousarray(vectors, dtype=np.float64).reshape(-1, 3)
        if len(v) != len(t):
            raise ValueError(f"transform_at: {len(v)} vectors but {len(t)} times")
        out = np.empty((len(t), 3))
        if not len(t):
            return out
        with self._lock:
            if not self._at:
                raise NoPoseError("no ATTITUDE received yet")
            if not self._pt:
                raise NoPoseError("no LOCAL_POSITION_NED received yet")
            lo, hi = _span(self._at, t, 2)
            at, att = np.array(self._at[lo:hi]), np.array(self._att[lo:hi])
            lo, hi = _span(self._pt, t, 1)
            pt, pos = np.array(self._pt[lo:hi]), np.array(self._pos[lo:hi])
            if hi < len(self._pt):                                     # the newest sample decides extrapolation
                pt, pos = np.append(pt, self._pt[-1]), np.vstack([pos, self._pos[-1]])
            vel = self._vel[-1].copy()
        q = np.ascontiguousarray(_short_way(euler_to_quat(att)))
        lib_nogil.register_deskew(ptr(v, np.float64), ptr(t, np.float64), len(t), ptr(at, np.float64),
                                  ptr(q, np.float64), len(at), ptr(pt, np.float64), ptr(pos, np.float64),
                                  len(pt), ptr(vel, np.float64), ptr(out, np.float64, writable=True))
        return out

    def rotate_at(self, times_s: np.ndarray, vectors: np.ndarray) -> np.ndarray:
        """(N, 3) body vectors turned into NED with the attitude at each of the (N,) times."""
        q = self._quats_at(np.asarray(times_s, dtype=np.float64).reshape(-1))
        ux, uy, uz, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
        v = np.asarray(vectors, dtype=np.float64).reshape(-1, 3)
        vx, vy, vz = v[:, 0], v[:, 1], v[:, 2]
        cx, cy, cz = 2.0 * (uy * vz - uz * vy), 2.0 * (uz * vx - ux * vz), 2.0 * (ux * vy - uy * vx)
        out = np.empty_like(v)                        # v + w c + u × c with c = 2 u × v
        out[:, 0] = vx + w * cx + (uy * cz - uz * cy)
        out[:, 1] = vy + w * cy + (uz * cx - ux * cz)
        out[:, 2] = vz + w * cz + (ux * cy - uy * cx)
        return out


def _span(times: list[float], t: np.ndarray, margin: int) -> tuple[int, int]:
    """[lo, hi) of the sorted sample ``times`` that interpolating over the (non-empty) ``t`` uses: up to
    ``margin`` samples at or before its first time and at or after its last."""
    return (max(bisect.bisect_right(times, float(t.min())) - margin, 0),
            min(bisect.bisect_left(times, float(t.max())) + margin, len(times)))


def _short_way(q: np.ndarray) -> np.ndarray:
    """(K, 4) quaternions, signs flipped in place so that each turns the short way round to the next."""
    flip = np.einsum("ij,ij->i", q[:-1], q[1:]) < 0
    q[1:] *= np.where(np.cumsum(flip) % 2 == 1, -1.0, 1.0)[:, None]
    return q


def _slerp(times: np.ndarray, quats: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions interpolated (spherical-linear) at (N,) ``t``, clamped to the ends."""
    if len(t) == 0:
        return np.zeros((0, 4))
    lo = max(int(np.searchsorted(times, t.min(), side="right")) - 2, 0)   # only the samples ``t`` spans
    hi = min(int(np.searchsorted(times, t.max(), side="right")) + 1, len(times))
    times, q = times[lo:hi], quats[lo:hi].copy()
    if len(times) < 2:
        return np.repeat(q[:1] / np.linalg.norm(q[0]), len(t), axis=0)
    _short_way(q)
    i = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
    s = np.clip((t - times[i]) / (times[i + 1] - times[i]), 0.0, 1.0)[:, None]
    th_seg = np.arccos(np.clip(np.einsum("ij,ij->i", q[:-1], q[1:]), -1.0, 1.0))   # per segment, not per point
    th = th_seg[i][:, None]
    sin_th = np.sin(th)
    small = sin_th < 1e-9
    safe = np.where(small, 1.0, sin_th)
    w0 = np.where(small, 1.0 - s, np.sin((1.0 - s) * th) / safe)
    w1 = np.where(small, s, np.sin(s * th) / safe)
    out = w0 * q[i] + w1 * q[i + 1]
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices of (N, 4) unit quaternions (x, y, z, w)."""
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1)], axis=1)
