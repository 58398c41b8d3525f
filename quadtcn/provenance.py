"""How a run was made: the command, UTC start and wall time, the machine, versions and git commit.

Every run directory's ``results.json`` and every benchmark JSON record these facts, from here.
"""

from __future__ import annotations

import datetime as _dt
import os
import platform
import sys
import time
from pathlib import Path


def git_state() -> tuple[str, bool]:
    """(HEAD commit, whether tracked files differ from it) of the checkout this code runs from; ("", False) outside git."""
    import subprocess

    def git(*cmd):
        try:
            return subprocess.run(["git", *cmd], capture_output=True, text=True, timeout=10,
                                  cwd=Path(__file__).parent).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    return git("rev-parse", "HEAD"), bool(git("status", "--porcelain", "--untracked-files=no"))


def record(started: float | None, git_at_start: tuple[str, bool] | None = None) -> dict:
    """How the run was made: command line, UTC start and wall time, CPU/GPU and cores, versions, git commit.

    The commit is the one at the start (``git_at_start``: the code the run imported); a checkout
    that changed before the end is recorded as ``git_changed_during_run`` with the end's state.
    """
    import jax

    import quadtcn

    cpu = next((line.split(":", 1)[1].strip() for line in _read_lines("/proc/cpuinfo") if line.startswith("model name")),
               platform.processor())
    now = git_state()
    commit, dirty = git_at_start or now
    record = {"command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
              "started_utc": _dt.datetime.fromtimestamp(started or time.time(), _dt.timezone.utc).isoformat(timespec="seconds"),
              "wall_seconds": round(time.time() - started, 1) if started else None,
              "cpu": cpu, "cores": os.cpu_count(), "devices": [str(d.device_kind) for d in jax.devices()],
              "jax": jax.__version__, "quadtcn": quadtcn.__version__, "git_commit": commit, "git_dirty": dirty}
    if git_at_start is not None and now != git_at_start:
        record["git_changed_during_run"] = f"{now[0][:10]}{' (dirty)' if now[1] else ''} at the end"
    return record


def _read_lines(path: str) -> list[str]:
    try:
        return Path(path).read_text().splitlines()
    except OSError:
        return []


def machine() -> str:
    return f"{platform.node()} {platform.machine()} {os.cpu_count()} cores, {platform.python_implementation()} {platform.python_version()}"
