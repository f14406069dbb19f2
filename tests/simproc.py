"""``aerolidar sim`` as a real subprocess on loopback, started and stopped by a test.

Each test file owns a range of ``--instance`` numbers (ports + i), so files never share ports:
signing 40-49, sitl protocol 60-73, fly 71-79, mavlink clients 80-81, doctor 84-86, bench fly 13,
autopilot wire 15-16, companion 17 (11-19 are clear of the others' ports: instance i listens on
14580 + i and streams to 14540 + i, so i and i ± 40 collide; 10 would stream to the GCS port 14550).
"""
from __future__ import annotations

import contextlib
import os
import pathlib
import signal
import subprocess
import sys
import threading

ROOT = pathlib.Path(__file__).resolve().parent.parent


class SimProcess:
    """``python -m aerolidar sim ARGS`` with its output collected; ``wait_ready()`` waits for its 'ready' line."""

    def __init__(self, *args: str):
        self.proc = subprocess.Popen([sys.executable, "-m", "aerolidar", "sim", *args], cwd=ROOT,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.lines: list[str] = []
        self._ready = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())
            if line.strip() == "ready":
                self._ready.set()

    def wait_ready(self, timeout_s: float = 90.0) -> None:
        if not self._ready.wait(timeout_s):
            self.proc.kill()
            raise AssertionError(f"simulator not ready in {timeout_s} s: {self.lines[-10:]}")

    def stop(self, sig=signal.SIGTERM, timeout_s: float = 20.0, check: bool = True) -> int:
        """Send ``sig`` and wait; a simulator that ignores it is killed (and, with ``check``, fails the test)."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            if check:
                raise AssertionError(f"simulator ignored {sig!r}: {self.lines[-10:]}") from None
            return self.proc.returncode


@contextlib.contextmanager
def simulator(instance: int, *args: str, speedup: float = 4):
    """A ready simulator on instance ``instance`` for the ``with`` block (yields its Popen); SIGINT after."""
    sim = SimProcess("--instance", str(instance), "--speedup", str(speedup), *args)
    try:
        sim.wait_ready()
        yield sim.proc
    finally:
        sim.stop(signal.SIGINT, timeout_s=15, check=False)
