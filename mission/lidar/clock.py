"""Which clock a Velodyne stamps its packets with, and the mapping of its stamps onto the autopilot's boot clock.

A VLP-16 / VLP-32C data packet carries one timestamp: µs past the top of the hour of block 0's first
firing (:mod:`mission.lidar.velodyne`). What "the hour" means depends on how the sensor is wired
(``lidar.time_source``):

* ``gps`` -- synchronised by GPS/PPS (the sensor's GPS input, NMEA + PPS): µs past the top of the
  **UTC** hour. The autopilot's SYSTEM_TIME pairs its UTC (``time_unix_usec``) with ``time_boot_ms``;
  boot = unix − (unix − boot), the hour resolved near the packet's arrival. Where the autopilot has no
  GPS time (``time_unix_usec`` 0), the host clock stands in (boot ↔ monotonic ↔ ``time.time()``).
* ``sensor`` -- free-running: the sensor counts from its own power-up and wraps each hour. boot =
  (stamp, hour-unwrapped) + offset; the offset is estimated from the packets' kernel receive stamps:
  the least-delayed packet of a sliding window (``arrival − (stamp + packet duration)`` has a floor at
  the true offset; jitter only adds), so it is robust to jitter and tracks a drifting oscillator. At
  each hour wrap the window starts afresh (the sensor's hour is its oscillator's, not the autopilot's).
* ``receive`` -- the stamps are not used: the packets are counted by their azimuth advance (one packet
  period per packet's worth of azimuth at the configured spin rate) and that count is placed on the
  boot clock like a free-running stamp (floor of the receive delays), so bursts and jitter do not go
  into the times; an arrival gap of more than 1.5 rotations starts the count afresh (a whole turn of
  packets lost in less than that is miscounted).
* ``sim`` -- this project's simulator's own convention: boot time mod 3600 s.
* ``auto`` -- decided from the first :data:`DETECT_PACKETS` packets once the autopilot's clock is
  known (see :meth:`LidarClock.detect`): stamps that do not advance in packet periods → ``receive``;
  least delay within :data:`MATCH_S` of the boot clock → ``sim``; of UTC → ``gps`` (it waits up to
  :data:`UTC_WAIT_S` for SYSTEM_TIME to bring the autopilot's UTC); else ``sensor``. That verdict is what is
  left when no clock matches, and late packets match none (a sender that stalled sends what fired meanwhile
  late, in a burst or, preempted itself, spread out): so ``sensor`` needs :data:`SENSOR_EVIDENCE_S` of
  packets judged by the least delay of all of them, and no burst among the newest (it waits up to
  UTC_WAIT_S for packets on time). A free-running sensor whose count happens to lie within MATCH_S of boot
  time or UTC is taken for that clock (an error of at most MATCH_S): on a real drone set the kind you wired.

Times: ``mono`` is ``time.monotonic()`` (kernel receive stamps are converted to it), ``boot`` the
autopilot's ``time_boot_ms`` in seconds, ``unix`` UTC seconds. :class:`BootClock` maps mono → boot from
telemetry arrivals (the least-delayed samples, at the measured rate: a simulator at ``--speedup K`` runs
K boot seconds per second).
"""
from __future__ import annotations

import collections
import math
import time
from dataclasses import dataclass
from typing import Callable, Iterable, Optional

import numpy as np

HOUR_S = 3600.0
KINDS = ("gps", "sensor", "receive", "sim")
DETECT_PACKETS = 12          # packets `auto` decides on (a VLP-16 rotation has ~75)
MATCH_S = 0.5                # least delay within ± this of a candidate clock: that clock (telemetry's own
                             # arrival delay, seen by Python rather than the kernel, makes boot_at early)
UTC_WAIT_S = 3.0             # auto waits this long (wall) for SYSTEM_TIME's UTC before using the host clock
SENSOR_EVIDENCE_S = 1.0      # auto calls a clock free-running only after this long (wall) of packets matched none
SENSOR_WINDOW_S = 2.0        # boot seconds of packets the free-running offset is the floor of


class _Floor:
    """The minimum of ``e`` over the samples of the last ``window_s`` (by their time ``t``): a monotone deque."""

    def __init__(self, window_s: float = SENSOR_WINDOW_S):
        self.window_s = window_s
        self._q: collections.deque[tuple[float, float]] = collections.deque()

    def push(self, t: float, e: float) -> float:
        q = self._q
        while q and q[-1][1] >= e:
            q.pop()
        q.append((t, e))
        while q[0][0] < t - self.window_s:
            q.popleft()
        return q[0][1]

    def clear(self) -> None:
        self._q.clear()

    @property
    def value(self) -> Optional[float]:
        return self._q[0][1] if self._q else None


class ClockError(ValueError):
    """A time source name that is not one of :data:`KINDS` (or ``auto``)."""


def wrap_hour(dt_s):
    """``dt_s`` folded into [−1800, 1800) s: the difference of two past-the-hour times (a float for a float)."""
    if isinstance(dt_s, float):
        return (dt_s + HOUR_S / 2) % HOUR_S - HOUR_S / 2
    return (np.asarray(dt_s, dtype=np.float64) + HOUR_S / 2) % HOUR_S - HOUR_S / 2


class BootClock:
    """mono → boot from (mono arrival, boot stamp) telemetry samples; ``samples()`` returns recent ones,
    oldest first (it keeps its own 3 s of them: a link's short buffer at a simulator's speed-up, or a burst
    after a stall, must not leave it without a clock).

    A sample arrives after its stamp, never before, so the line boot = offset + rate · mono lies on the
    samples' upper envelope: the rate is the slope between the least-delayed samples of the older and
    the newer half of the window, the offset the least-delayed sample's. None until the samples first
    span 0.5 s (a simulator's speed-up must be measured before it is used); after that a window too short
    to fit keeps the last fit. Recomputed at most every 20 ms.
    """

    WINDOW_S, FIRST_SPAN_S = 3.0, 0.5

    def __init__(self, samples: Callable[[], Iterable[tuple[float, float]]]):
        self._samples = samples
        self._hist: collections.deque[tuple[float, float]] = collections.deque()
        self._fit: Optional[tuple[float, float]] = None          # (offset, rate)
        self._fit_at = -math.inf

    def _take(self) -> None:
        last = self._hist[-1][0] if self._hist else -math.inf
        for m, b in self._samples():
            if m > last:
                self._hist.append((float(m), float(b)))
                last = m
        h = self._hist
        while len(h) > 8 and h[0][0] < h[-1][0] - self.WINDOW_S:
            h.popleft()

    def _refit(self, now: float) -> Optional[tuple[float, float]]:
        if now - self._fit_at < 0.02:
            return self._fit
        self._fit_at = now
        self._take()
        s = np.asarray(self._hist, dtype=np.float64).reshape(-1, 2)
        if len(s) < 4:
            return self._fit
        span = s[-1, 0] - s[0, 0]
        if span < (self.FIRST_SPAN_S if self._fit is None else 0.2) or s[-1, 1] <= s[0, 1]:
            return self._fit
        rate = (s[-1, 1] - s[0, 1]) / span
        half = s[:, 0] < s[0, 0] + span / 2
        for _ in range(2):                           # slope between the two halves' least-delayed samples
            e = s[:, 1] - rate * s[:, 0]
            i, j = np.flatnonzero(half)[np.argmax(e[half])], np.flatnonzero(~half)[np.argmax(e[~half])]
            if s[j, 0] - s[i, 0] < 0.1 or s[j, 1] <= s[i, 1]:
                break
            rate = (s[j, 1] - s[i, 1]) / (s[j, 0] - s[i, 0])
        self._fit = (float(np.max(s[:, 1] - rate * s[:, 0])), float(rate))
        return self._fit

    def boot_at(self, mono_s: float) -> Optional[float]:
        """The autopilot's boot time (s) at ``mono_s``; None before the samples first span 0.5 s."""
        fit = self._refit(time.monotonic())
        return None if fit is None else fit[0] + fit[1] * float(mono_s)

    @property
    def rate(self) -> float:
        """Boot seconds per monotonic second (1 for a real autopilot; 1 until measured)."""
        fit = self._refit(time.monotonic())
        return 1.0 if fit is None else fit[1]


class UtcOffset:
    """The autopilot's UTC − boot (s) at any boot time, from its SYSTEM_TIME samples (boot s, UTC − boot s).

    Two things move a sample off the truth. ``time_boot_ms`` is truncated to the ms, so a sample's UTC −
    boot is ≥ the truth by < 1 ms. And a SITL's boot clock is its simulation's, its UTC the host's: PX4
    v1.18 SIH at speed 1 runs its boot clock 0.6 % slow of UTC on a quiet host and 20 % slow on a loaded
    one, so UTC − boot drifts by up to 0.2 s per boot second (a real autopilot's crystal: ppm). The estimate
    at boot time x is the least of the last ``n`` samples, each carried to x at the drift rate r fitted
    over them (least squares of u on b)::

        u(x) = min_i (u_i + r (x − b_i))

    With r = 0 this is the least of the last few samples. A sample more than ``JUMP_S`` off the estimate (a
    new UTC source, a reboot) starts afresh from it.
    """

    JUMP_S = 1.0

    def __init__(self, n: int = 10):
        self._s: collections.deque[tuple[float, float]] = collections.deque(maxlen=n)
        self.rate = 0.0
        """d(UTC − boot)/d(boot) fitted over the samples (0 with fewer than 2 spanning 0.5 s)."""

    def add(self, boot_s: float, u_s: float) -> None:
        """One SYSTEM_TIME sample (its ``time_boot_ms`` in s, its UTC − boot in s); a repeat is ignored."""
        b, u = float(boot_s), float(u_s)
        if self._s and self._s[-1][0] == b:
            return
        if self._s and abs(u - self.at(b)) > self.JUMP_S:
            self._s.clear()
        self._s.append((b, u))
        s = np.asarray(self._s, dtype=np.float64)
        if len(s) < 2 or s[-1, 0] - s[0, 0] < 0.5:
            self.rate = 0.0
        else:
            d = s[:, 0] - s[:, 0].mean()
            self.rate = float((d * (s[:, 1] - s[:, 1].mean())).sum() / (d * d).sum())

    def at(self, boot_s: float) -> Optional[float]:
        """u(boot_s) (class doc); None before the first sample."""
        if not self._s:
            return None
        r = self.rate
        return min(u + r * (float(boot_s) - b) for b, u in self._s)


@dataclass
class ClockReport:
    """What :class:`LidarClock` found: ``kind``; ``offset_s`` boot − sensor time (sim 0; gps −(unix − boot)
    folded into the hour; sensor the estimate; receive None); the packets' delay (arrival − end of the
    packet, boot ms): median and p95 − p5 (``jitter_ms``), over the last ``samples`` packets; ``source``
    of UTC for gps ("SYSTEM_TIME" or "host clock"); ``rewraps`` hour wraps of a free-running clock."""
    kind: str
    offset_s: Optional[float]
    delay_ms: Optional[float]
    jitter_ms: Optional[float]
    samples: int
    source: str = ""
    rewraps: int = 0

    def describe(self) -> str:
        name = {"gps": "GPS-synced (µs past the UTC hour" + (f", UTC from {self.source})" if self.source else ")"),
                "sensor": "free-running sensor clock", "receive": "receive time (stamps unused)",
                "sim": "simulator clock (boot time mod 1 h)"}.get(self.kind, self.kind)
        out = name
        if self.offset_s is not None and self.kind == "sensor":
            out += f", offset {self.offset_s:+.6f} s"
        if self.delay_ms is not None:
            out += f", delay {self.delay_ms:.2f} ms, jitter {self.jitter_ms:.2f} ms ({self.samples} packets)"
        if self.rewraps:
            out += f", {self.rewraps} hour wrap(s)"
        return out


class LidarClock:
    """Maps packet stamps to boot time for one stream (see the module doc).

    ``kind``: one of :data:`KINDS` or ``"auto"``. ``boot``: mono → boot (:class:`BootClock`, or None: the
    ``sim`` kind needs none). ``unix_minus_boot()``: the autopilot's newest SYSTEM_TIME as (its boot time s,
    UTC − boot s), or UTC − boot alone (its boot time then taken as the packet's arrival), None without GPS
    time (then the host clock stands in); :class:`UtcOffset` carries it to each packet's time.
    ``packet_s``: a packet's duration, block 0's first firing to the end of its last (when it is sent; also
    the stamp step between two packets).

    :meth:`boot_s` is the one call per packet: the packet's first firing on the boot clock, or None
    while ``auto`` has not decided (or no telemetry has come yet).
    """

    def __init__(self, kind: str = "auto", boot: BootClock | None = None,
                 unix_minus_boot: Callable[[], Optional[float]] = lambda: None, packet_s: float = 1.3e-3,
                 reference_s: Callable[[], Optional[float]] = lambda: None, spin_cdeg_s: float = 360000.0):
        if kind not in KINDS and kind != "auto":
            raise ClockError(f"lidar.time_source must be auto or one of {', '.join(KINDS)}, got {kind!r}")
        self.requested = kind
        self.kind: Optional[str] = None if kind == "auto" else kind
        if self.kind is None and boot is None:       # nothing to compare with: the simulator's convention
            self.kind = "sim"
        self.boot, self.unix_minus_boot, self.packet_s = boot, unix_minus_boot, float(packet_s)
        self.reference_s = reference_s
        self.detected_after = 0                      # packets `auto` judged against the clocks (0: not auto / not yet)
        self.detected_after_s = 0.0                  # wall s from the first packet to the decision (unclocked)
        self.detected_least_delay_s: dict[str, float] = {}   # auto's evidence: least delay vs each clock
        self._waiting_since: Optional[float] = None  # auto: the first packet's arrival (mono)
        self._judged_since: Optional[float] = None   # auto: the first packet judged against the clocks (mono)
        self._packets_seen = 0
        self._judged_from = 0                        # auto: packets seen before the first one judged
        self.utc_source = ""
        self._utc = UtcOffset()                      # recent SYSTEM_TIME samples: UTC − boot at any boot time
        self._utc_last = None                        # the last value unix_minus_boot() gave
        self._seen: list[tuple[float, float]] = []   # (stamp s past the hour, mono) while detecting
        self._delays: collections.deque[float] = collections.deque(maxlen=512)   # arrival − end, boot s
        self.spin_cdeg_s = float(spin_cdeg_s)
        self._sensor_hours = 0
        self._sensor_last: Optional[float] = None
        self._floor = _Floor()
        self._sensor_offset: Optional[float] = None
        self.rewraps = 0
        self._rx: Optional[tuple[float, float, float]] = None    # receive: (count s, first azimuth, arrival boot)
        self.last_count_s = 0.0                      # receive: the last packet's count (its own time line)
        self._offset_now: Optional[float] = None     # sensor / receive: the offset in use (see _applied)
        self._last_az: Optional[float] = None
        self.arrival = (math.nan, None)              # the last boot_s call's (arrival mono, arrival boot)

    # ------------------------------------------------------------------ per packet
    def boot_s(self, stamp_s: float, arrival_mono_s: float, azimuth_cdeg: float = 0.0) -> Optional[float]:
        """Block 0's first firing on the boot clock for a packet stamped ``stamp_s`` (s past the hour) whose
        block 0 azimuth is ``azimuth_cdeg`` (0.01°) that arrived at ``arrival_mono_s``; None while undecided."""
        if self.kind is None:
            self._seen.append((float(stamp_s), float(arrival_mono_s), float(azimuth_cdeg)))
            self._packets_seen += 1
            if self._waiting_since is None:
                self._waiting_since = float(arrival_mono_s)
            n = len(self._seen)                      # decide on packet 12, then every 12th while waiting
            if n < DETECT_PACKETS or n % DETECT_PACKETS or not self.detect():
                if n >= 4 * DETECT_PACKETS and n % DETECT_PACKETS == 0:
                    del self._seen[:DETECT_PACKETS]  # judged already: their least delays are kept
                return None
        arr = self.boot.boot_at(arrival_mono_s) if self.boot is not None else None
        self.arrival = (arrival_mono_s, arr)
        kind = self.kind
        if kind == "sim":
            ref = arr if arr is not None else self.reference_s()
            t = stamp_s if ref is None else float(unwrap_near(stamp_s, ref - self.packet_s))
        elif kind == "gps":
            if arr is None:
                return None
            u = self._unix_minus_boot(arrival_mono_s, arr)
            t = float(unwrap_near(stamp_s, arr + u - self.packet_s)) - u
        elif kind == "sensor":
            if arr is None:
                return None
            t = self._sensor(stamp_s, arr, float(azimuth_cdeg))
            if t is None:
                return None
        else:                                        # receive
            if arr is None:
                return None
            t = self._receive(float(azimuth_cdeg), arr)
        if arr is not None:
            self._delays.append(arr - (t + self.packet_s))
        return t

    def _unix_minus_boot(self, mono_s: float, boot_s: float) -> float:
        got = self.unix_minus_boot()
        if got is not None:
            self.utc_source = "SYSTEM_TIME"
            if got != self._utc_last:                # a new SYSTEM_TIME
                self._utc_last = got
                b, u = got if isinstance(got, tuple) else (boot_s, got)
                self._utc.add(b, u)
            return self._utc.at(boot_s)
        self.utc_source = "host clock"
        return (time.time() - time.monotonic() + mono_s) - boot_s

    def _sensor(self, stamp_s: float, arrival_boot_s: float, azimuth_cdeg: float = 0.0) -> Optional[float]:
        """Free-running: unwrap the hour (a stamp 30 min below the last: the sensor wrapped), keep the
        floor of arrival − (stamp + duration) over the last SENSOR_WINDOW_S, boot = stamp + floor."""
        hours = self._sensor_hours
        if self._sensor_last is not None:
            d = stamp_s - self._sensor_last
            if d < -HOUR_S / 2:                      # the sensor's hour wrapped
                self._sensor_hours += 1
                hours = self._sensor_hours
                self.rewraps += 1
                self._sensor_last = stamp_s
                f = self._floor.value
                if f is not None and abs(arrival_boot_s - (stamp_s + HOUR_S * hours + self.packet_s) - f) > 1.0:
                    self._floor.clear()              # not an hour of the sensor's clock: re-estimate
                    self._offset_now = None
            elif d > HOUR_S / 2:                     # a packet from before the wrap, reordered
                hours -= 1
            else:
                self._sensor_last = max(self._sensor_last, stamp_s)
        else:
            self._sensor_last = stamp_s
        s = stamp_s + HOUR_S * hours
        floor = self._floor.push(arrival_boot_s, arrival_boot_s - (s + self.packet_s))
        self._sensor_offset = self._applied(floor, azimuth_cdeg)
        return s + self._sensor_offset

    def _applied(self, floor: float, azimuth_cdeg: float) -> float:
        """The offset the stamps get: the floor, taken over when a rotation begins (the azimuth wrapped) or
        when it moved by more than 50 ms, so that one rotation's returns share one offset (no squeeze)."""
        last = self._last_az
        self._last_az = azimuth_cdeg
        if self._offset_now is None or (last is not None and azimuth_cdeg < last) \
                or abs(floor - self._offset_now) > 0.05:
            self._offset_now = floor
        return self._offset_now

    def _receive(self, azimuth_cdeg: float, arrival_boot_s: float) -> float:
        """Receive time: count packets by azimuth advance, place the count with the delay floor."""
        rot_s = 36000.0 / self.spin_cdeg_s
        last = self._rx
        gap = None if last is None else arrival_boot_s - last[2]
        if gap is None or not -rot_s <= gap <= 1.5 * rot_s:
            count = arrival_boot_s - self.packet_s                  # afresh: anchored at this arrival
            self._floor.clear()
            self._offset_now = None
        else:                                        # the azimuth advance (arrival gaps are no guide: bursts)
            advance = ((azimuth_cdeg - last[1]) % 36000.0) / self.spin_cdeg_s
            count = last[0] + round(advance / self.packet_s) * self.packet_s
        self._rx = (count, azimuth_cdeg, arrival_boot_s)
        self.last_count_s = count
        floor = self._floor.push(arrival_boot_s, arrival_boot_s - (count + self.packet_s))
        return count + self._applied(floor, azimuth_cdeg)

    # ------------------------------------------------------------------ auto
    def detect(self, force: bool = False) -> bool:
        """Decide ``kind`` from the packets seen so far (``auto``); False if the autopilot's clock is not known
        yet or, unless ``force``, while it waits for SYSTEM_TIME's UTC or for the evidence ``sensor`` needs
        (module doc). The least delays against each clock are kept over every packet judged."""
        if self.boot is None:
            self.kind, self.detected_after = "sim", self._packets_seen
            return True
        seen = self._seen
        arr = [self.boot.boot_at(m) for _, m, _ in seen]
        if any(a is None for a in arr):
            return False
        stamps = np.array([s for s, _, _ in seen])
        arr = np.array(arr, dtype=np.float64)
        waited = seen[-1][1] - self._waiting_since
        if not force and self.unix_minus_boot() is None and waited < UTC_WAIT_S:
            return False                             # no UTC from the autopilot yet: wait for SYSTEM_TIME
        if self._judged_since is None:               # from here on the packets are judged
            self._judged_since, self._judged_from = seen[0][1], self._packets_seen - len(seen)
        kind = "sensor"
        if not _advances_in_periods(stamps, self.packet_s):
            kind = "receive"
        else:
            end = stamps + self.packet_s
            u = np.array([self._unix_minus_boot(m, a) for (_, m, _), a in zip(seen, arr)])
            least = self.detected_least_delay_s
            for k, d in (("sim", wrap_hour(arr - end)), ("gps", wrap_hour(arr + u - end))):
                d = float(np.min(d))                 # a delay's floor: the least of every packet judged
                least[k] = round(min(d, least.get(k, math.inf)), 6)
            cands = [(abs(d), k) for k, d in least.items() if -MATCH_S <= d <= MATCH_S]
            if cands:
                kind = min(cands)[1]
            else:
                judged = seen[-1][1] - self._judged_since
                if not force and (judged < SENSOR_EVIDENCE_S or judged < UTC_WAIT_S and _in_a_burst(
                        stamps[-DETECT_PACKETS:], arr[-DETECT_PACKETS:])):
                    return False                     # late packets match no clock: wait for ones on time
        self.kind, self.detected_after = kind, self._packets_seen - self._judged_from
        self.detected_after_s = round(seen[-1][1] - self._waiting_since, 6)
        replay, self._seen = seen[-DETECT_PACKETS:], []
        for s, m, a in replay:                       # seed the offset floor / delay statistics (recent ones only)
            self.boot_s(s, m, a)
        return True

    # ------------------------------------------------------------------ report
    def report(self) -> ClockReport:
        """What was found so far (``kind`` "undecided" while ``auto`` waits)."""
        d = np.array(self._delays, dtype=np.float64)
        off = {"sim": 0.0, "sensor": self._sensor_offset, "receive": None}.get(self.kind or "", None)
        if self.kind == "gps" and self.boot is not None:
            now = time.monotonic()
            b = self.boot.boot_at(now)
            off = None if b is None else -float(self._unix_minus_boot(now, b) % HOUR_S)
        return ClockReport(self.kind or "undecided", off,
                           float(np.median(d) * 1e3) if len(d) else None,
                           float((np.percentile(d, 95) - np.percentile(d, 5)) * 1e3) if len(d) else None,
                           int(len(d)), self.utc_source if self.kind == "gps" else "", self.rewraps)


def unwrap_near(t_past_hour_s, reference_s: float):
    """k·3600 + t_past_hour_s nearest to ``reference_s`` (a float for a float)."""
    if isinstance(t_past_hour_s, float):
        return t_past_hour_s + HOUR_S * round((reference_s - t_past_hour_s) / HOUR_S)
    t = np.asarray(t_past_hour_s, dtype=np.float64)
    return t + HOUR_S * np.round((reference_s - t) / HOUR_S)


def _sorted_stamps(stamps_s: np.ndarray) -> np.ndarray:
    """Stamps (s past the hour) sorted in firing order: shifted by half an hour where the hour wrapped among them."""
    s = np.sort(np.asarray(stamps_s, dtype=np.float64))
    if len(s) > 1 and s[-1] - s[0] > HOUR_S / 2:     # the hour wrapped among them
        s = np.sort((s + HOUR_S / 2) % HOUR_S)
    return s


def _in_a_burst(stamps_s: np.ndarray, arrivals_s: np.ndarray) -> bool:
    """Whether packets stamped ``stamps_s`` arrived (``arrivals_s``, the same clock's seconds) in under half the
    time their stamps span: sent together after a stall of the sender, none of them on time."""
    s = _sorted_stamps(stamps_s)
    a = np.asarray(arrivals_s, dtype=np.float64)
    return len(s) > 1 and float(a.max() - a.min()) < 0.5 * float(s[-1] - s[0])


def _advances_in_periods(stamps_s: np.ndarray, period_s: float, share: float = 0.7) -> bool:
    """Sorted, neighbouring stamps differ by k packet periods (1 ≤ k ≤ 8, 5 % or 3 µs) for at least
    ``share`` of the pairs: a clock that ticks with the firings (lost or reordered packets allowed)."""
    d = np.diff(_sorted_stamps(stamps_s))
    k = np.round(d / period_s)
    ok = (k >= 1) & (k <= 8) & (np.abs(d - k * period_s) <= np.maximum(0.05 * period_s, 3e-6))
    return bool(len(d)) and float(ok.mean()) >= share
