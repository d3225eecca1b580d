"""What `matview explore` and `matview explore --app` share: the working folder and photo checks,
and one runner for the server process (JupyterLab or Voilà)."""

from __future__ import annotations

import ipaddress
import signal
import subprocess
from pathlib import Path


LOOPBACK_NAMES = ("localhost",)


def is_loopback(ip: str) -> bool:
    """Whether the address `ip` (as given to --ip) serves this machine only."""
    if ip in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(ip.strip("[]")).is_loopback
    except ValueError:
        return False


def prepare_workdir(args) -> Path:
    """The checks and the photo record both front ends share: the working folder, PHOTO (the
    error `matview capture` gives), the port; PHOTO is saved as the explorer's current photo."""
    workdir = args.dir.resolve()
    if not workdir.is_dir():
        raise FileNotFoundError(f"working folder not found: {workdir}")
    photo = None
    if args.photo is not None:
        from matview.capture import check_photos  # loads torch: only when a photo is given

        photo = args.photo.resolve()
        check_photos([photo])
    if not 0 < args.port < 65536:
        raise ValueError(f"--port must be in 1..65535, got {args.port}")
    if photo is not None:
        from matview.app.state import save_settings  # the explorer's state module, only when a photo is given

        save_settings(workdir, {"photos": [str(photo)]})
    return workdir


def serve(command: list[str], env: dict[str, str], cwd: Path) -> int:
    """Run the server `command` until it exits; Ctrl-C or a SIGTERM to matview stops it (after
    10 s of grace, killed). Returns its exit status."""
    process = subprocess.Popen(command, env=env, cwd=cwd)
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        return process.wait()
    except KeyboardInterrupt:
        process.terminate()
        try:
            return process.wait(10)
        except subprocess.TimeoutExpired:
            process.kill()
            return process.wait()
    finally:
        signal.signal(signal.SIGTERM, previous)


def _interrupt(signum, frame):
    raise KeyboardInterrupt
