"""`make up` / `make down`: the service in the background, for a one-terminal quick start.

    python scripts/serve_bg.py up [--host H] [--port P] [--timeout-s S]
    python scripts/serve_bg.py down

``up`` starts ``python -m uvicorn app.main:app`` detached from the terminal (its output in
``.ssp-serve.log``, its pid in ``.ssp-serve.pid``, both in the working directory), waits until
``/readyz`` answers 200 (the default model is warmed up) and exits 0; it exits 1 with the
log's tail when the server dies or is not ready within ``--timeout-s`` seconds (then it is
stopped again). ``down`` stops the server started by ``up`` (SIGTERM, then SIGKILL after 10 s).
The service's own settings are the ``SSP_*`` environment variables (README, Settings).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

PID_FILE = Path(".ssp-serve.pid")
LOG_FILE = Path(".ssp-serve.log")


def _alive(pid: int) -> bool:
    try:
        # Our own child (``up`` stopping a server that failed to start) stays a zombie, which
        # signal 0 still reaches, until it is reaped: reap it here.
        if os.waitpid(pid, os.WNOHANG)[0] == pid:
            return False
    except ChildProcessError:  # not our child (`make down`): its parent reaps it
        pass
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # pragma: no cover - someone else's process
        return True
    return True


def _running_pid() -> int | None:
    """The pid of the server ``up`` started, if it still runs."""
    try:
        pid = int(PID_FILE.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None
    cmdline = Path(f"/proc/{pid}/cmdline")
    if cmdline.exists() and b"app.main:app" not in cmdline.read_bytes():
        return None  # the pid was reused by another program: never signal that one
    return pid if _alive(pid) else None


def _ready(url: str) -> tuple[int, str]:
    try:
        with urllib.request.urlopen(url + "/readyz", timeout=2.0) as r:
            return r.status, r.read().decode()
    except urllib.error.HTTPError as e:
        return e.code, e.read().decode()
    except OSError:
        return 0, ""


def _tail(n: int = 20) -> str:
    try:
        return "\n".join(LOG_FILE.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return "(no log)"


def up(host: str, port: int, timeout_s: float) -> int:
    """Start the server in the background and wait for /readyz; returns the exit code."""
    url = f"http://{host}:{port}"
    if _running_pid() is not None:
        print(f"already running (pid {_running_pid()}, {PID_FILE}); `make down` first",
              file=sys.stderr)
        return 1
    cmd = [sys.executable, "-m", "uvicorn", "app.main:app", "--host", host, "--port",
           str(port)]
    with open(LOG_FILE, "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)
    PID_FILE.write_text(f"{proc.pid}\n")
    t0 = time.monotonic()
    while True:
        code, body = _ready(url)
        if code == 200:
            models = json.loads(body).get("models", [])
            print(f"ssp-serve ready at {url} in {time.monotonic() - t0:.1f} s (pid {proc.pid}, "
                  f"log {LOG_FILE}; serving {', '.join(models)}; others may still be "
                  f"loading: GET /v1/models). Stop it with `make down`.")
            return 0
        failed = code == 503 and '"error"' in body
        if proc.poll() is not None or failed or time.monotonic() - t0 > timeout_s:
            why = (f"exited with {proc.returncode}" if proc.poll() is not None
                   else "failed to load its default model" if failed
                   else f"not ready after {timeout_s:.0f} s")
            print(f"ssp-serve {why}; last lines of {LOG_FILE}:\n{_tail()}", file=sys.stderr)
            down()
            return 1
        time.sleep(0.25)


def down() -> int:
    """Stop the server started by :func:`up` (no-op when none runs)."""
    pid = _running_pid()
    if pid is None:
        PID_FILE.unlink(missing_ok=True)
        print("ssp-serve is not running")
        return 0
    os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + 10.0
    while _alive(pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    if _alive(pid):
        os.kill(pid, signal.SIGKILL)
    PID_FILE.unlink(missing_ok=True)
    print(f"ssp-serve stopped (pid {pid})")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    u = sub.add_parser("up", help="start in the background, wait for /readyz")
    u.add_argument("--host", default="127.0.0.1")
    u.add_argument("--port", type=int, default=8000)
    u.add_argument("--timeout-s", type=float, default=120.0, help="readiness wait (seconds)")
    sub.add_parser("down", help="stop the server started by up")
    args = p.parse_args(argv)
    return up(args.host, args.port, args.timeout_s) if args.cmd == "up" else down()


if __name__ == "__main__":
    sys.exit(main())
