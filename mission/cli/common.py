"""What every ``aerolidar`` command shares: the config options, clean errors, the run folder.

A command module defines ``main(argv, prog) -> int`` and usually looks like::

    def main(argv=None, prog="aerolidar thing"):
        parser = command_parser(prog, "what it does")
        parser.add_argument(...)
        return run_cli(parser, argv, _run)      # _run(args, cfg) -> int
"""
from __future__ import annotations

import argparse
import datetime as _dt
import os
import pathlib
import signal
import sys
import threading
from typing import Callable

from mission.config import CONFIG_DIR, Config, ConfigError, load_config

def _logs_dir() -> pathlib.Path:
    """``$AEROLIDAR_LOGS``, else the checkout's ``logs/``, else ``./logs`` (an installed copy)."""
    if os.environ.get("AEROLIDAR_LOGS"):
        return pathlib.Path(os.environ["AEROLIDAR_LOGS"]).resolve()
    checkout = pathlib.Path(__file__).resolve().parents[2] / "logs"
    return checkout if (checkout / "README.md").is_file() else pathlib.Path.cwd().resolve() / "logs"


LOGS_DIR = _logs_dir()


class CommandError(RuntimeError):
    """A failure a user can act on: printed as one line, exit status ``status``."""

    def __init__(self, message: str, status: int = 1):
        super().__init__(message)
        self.status = status


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows an option's default, except where there is none worth showing (None, [], a flag's False) or the
    help already says it ("(default ..."). A default of 0 is shown (``0 == False``, so not by ``in``)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        d = action.default
        if d is None or d is False or d == [] or d is argparse.SUPPRESS or "(default" in (action.help or ""):
            return action.help or ""
        return super()._get_help_string(action)


class _OneLineParser(argparse.ArgumentParser):
    """argparse with its errors in one line (``prog: message (see prog --help)``), exit status 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")


def command_parser(prog: str, description: str, *, config: bool = True) -> argparse.ArgumentParser:
    """An argparse parser with ``--config`` and repeatable ``--set KEY=VALUE``."""
    parser = _OneLineParser(prog=prog, description=description, formatter_class=_HelpFormatter)
    if config:
        presets = ", ".join(sorted(f.stem for f in CONFIG_DIR.glob("*.yaml") if f.stem != "default"))
        parser.add_argument("--config", metavar="YAML", default=None,
                            help=f"config file or preset name ({presets or 'none installed'}); "
                                 "without it: configs/default.yaml")
        parser.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                            help="override one setting, e.g. --set lidar.model=vlp32c (repeatable)")
    return parser


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def stop_on_sigterm() -> None:
    """From now on SIGTERM (``kill``, ``timeout``, a scheduler ending the job) stops this command as Ctrl-C
    does, so its ``finally`` blocks and context managers run: a child simulator is stopped, a checkpoint
    written. (Python's default ends the process at once, leaving children behind.) Main thread only."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _interrupt)


def run_cli(parser: argparse.ArgumentParser, argv: list[str] | None,
            body: Callable[[argparse.Namespace, Config | None], int]) -> int:
    """Parse ``argv``, load the config, run ``body``; turn known errors into one line and a status."""
    args = parser.parse_args(argv)
    try:
        cfg = load_config(args.config, args.overrides) if hasattr(args, "config") else None
        return int(body(args, cfg) or 0)
    except ConfigError as e:
        print(f"{parser.prog}: config error: {e}", file=sys.stderr)
        return 2
    except CommandError as e:
        print(f"{parser.prog}: {e}", file=sys.stderr)
        return e.status
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return 130


def new_run_folder(name: str, out: str | pathlib.Path | None = None, cfg: Config | None = None) -> pathlib.Path:
    """Create ``logs/<time>-<name>/`` (or ``out``) and write the resolved config into it.

    Returns the folder as an absolute path (libraries such as minari misplace relative ones)."""
    if out is None:
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        folder = LOGS_DIR / f"{stamp}-{name}"
        i = 1
        while folder.exists():
            folder = LOGS_DIR / f"{stamp}-{name}-{i}"
            i += 1
    else:
        folder = pathlib.Path(out).resolve()
    folder.mkdir(parents=True, exist_ok=True)
    if cfg is not None:
        cfg.dump(folder / "config.yaml")
    return folder
