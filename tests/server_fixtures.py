"""Helpers for the server tests: a real ``rig serve`` on loopback, on free ports, in a subprocess.

Waiting loops here are bounded waits for something to happen (a server to
answer, a run to end); no test asserts on how long anything took.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

#: Upper bound of the wait for the server to answer, s (the controller process compiles kernels).
STARTUP_WAIT_S: float = 120.0
#: Upper bound of the wait for a run to end, s.
RUN_WAIT_S: float = 120.0
#: Control rate of the test servers, Hz: low enough that a loaded 2-core CI machine keeps its deadlines
#: (these tests are about the API; the loop's rate has its own benchmark).
TEST_RATE_HZ: float = 100.0
REPO_ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def serve_command(*args: str) -> list[str]:
    """The argv of ``rig serve ARGS`` with this interpreter."""
    return [sys.executable, "-m", "rig.cli", "serve", *args]


@dataclass
class ServerProcess:
    """A running ``rig serve``: its URL, ports, runs folder, token and process."""

    process: subprocess.Popen[bytes]
    port: int
    viser_port: int | None
    runs_dir: Path
    log_path: Path
    token: str | None = None
    client: httpx.Client = field(init=False)

    def __post_init__(self) -> None:
        self.client = httpx.Client(base_url=self.url, timeout=60.0)

    @property
    def url(self) -> str:
        """Base URL, e.g. http://127.0.0.1:PORT."""
        return f"http://127.0.0.1:{self.port}"

    def auth(self) -> dict[str, str]:
        """The Authorization header for this server's token (empty when none)."""
        return {"Authorization": f"Bearer {self.token}"} if self.token else {}

    def post(self, path: str, json: Any = None, **kwargs: Any) -> httpx.Response:
        """POST with the token."""
        headers = {**self.auth(), **kwargs.pop("headers", {})}
        return self.client.post(path, json=json, headers=headers, **kwargs)

    def get(self, path: str, **kwargs: Any) -> httpx.Response:
        """GET (never needs a token)."""
        return self.client.get(path, **kwargs)

    def log(self) -> str:
        """What the server printed so far."""
        return self.log_path.read_text(errors="replace")

    def wait_ready(self) -> None:
        """Wait until GET /api/status answers 200 (or fail with the server's output)."""
        deadline = time.monotonic() + STARTUP_WAIT_S
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise AssertionError(f"rig serve exited with {self.process.returncode}:\n{self.log()}")
            with contextlib.suppress(httpx.HTTPError):
                if self.client.get("/api/status", timeout=5.0).status_code == 200:
                    return
            time.sleep(0.2)
        raise AssertionError(f"rig serve did not answer within {STARTUP_WAIT_S} s:\n{self.log()}")

    def status(self) -> dict[str, Any]:
        """GET /api/status as a dict."""
        response = self.get("/api/status")
        assert response.status_code == 200, response.text
        return response.json()

    def wait_state(self, state: str, wait_s: float = RUN_WAIT_S) -> dict[str, Any]:
        """Wait until the rig's state is ``state``; returns the status."""
        deadline = time.monotonic() + wait_s
        status = self.status()
        while status["state"] != state and time.monotonic() < deadline:
            assert not (status["state"] == "faulted" and state != "faulted"), f"the rig faulted: {status}"
            time.sleep(0.1)
            status = self.status()
        assert status["state"] == state, status
        return status

    def wait_run_listed(self, run_id: str, statuses: tuple[str, ...], wait_s: float = RUN_WAIT_S) -> dict[str, Any]:
        """Wait until run ``run_id`` is listed with one of ``statuses``; returns its listing entry."""
        deadline = time.monotonic() + wait_s
        entry: dict[str, Any] | None = None
        while time.monotonic() < deadline:
            runs = self.get("/api/runs").json()
            entry = next((r for r in runs if r["run_id"] == run_id), None)
            if entry is not None and entry["status"] in statuses:
                return entry
            time.sleep(0.1)
        raise AssertionError(f"run {run_id} not listed as {statuses}: {entry}")

    def stop(self, sig: int = signal.SIGTERM, wait_s: float = 60.0) -> int:
        """Send ``sig`` and wait for the exit; returns the exit status."""
        self.client.close()
        if self.process.poll() is None:
            self.process.send_signal(sig)
            try:
                self.process.wait(wait_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
                message = f"rig serve did not end within {wait_s} s of signal {sig}:\n{self.log()}"
                raise AssertionError(message) from None
        return int(self.process.returncode)


#: No server test is about the deadline-miss budget or the host watchdog; this VM pauses processes for up
#: to ~0.1 s, so the tests give both room that such a pause cannot fake a fault (defaults: 100 ms, 10 periods).
STALL_TOLERANT = ("--max-miss-ms", "5000", "--miss-budget", "1.0", "--host-watchdog-periods", "50")


def start_server(
    tmp_dir: Path, *extra: str, token: str | None = None, viser: bool = True, env: dict[str, str] | None = None
) -> ServerProcess:
    """Start ``rig serve`` on free loopback ports with its runs in ``tmp_dir/runs``, and wait until it answers."""
    port = free_port()
    viser_port = free_port() if viser else None
    runs_dir = tmp_dir / "runs"
    args = ["--port", str(port), "--runs", str(runs_dir), "--rate", str(TEST_RATE_HZ), *STALL_TOLERANT, *extra]
    args += ["--viser-port", str(viser_port)] if viser_port else ["--no-viser"]
    if token:
        args += ["--token", token]
    log_path = tmp_dir / f"serve-{port}.log"
    run_env = {k: v for k, v in os.environ.items() if k != "RIG_TOKEN"}
    run_env.update(env or {})
    with log_path.open("wb") as log:
        process = subprocess.Popen(
            serve_command(*args), stdout=log, stderr=subprocess.STDOUT, cwd=REPO_ROOT, env=run_env
        )
    server = ServerProcess(process, port, viser_port, runs_dir, log_path, token)
    try:
        server.wait_ready()
    except BaseException:
        server.stop(signal.SIGKILL, wait_s=10.0)
        raise
    return server


@contextlib.contextmanager
def running_server(tmp_dir: Path, *extra: str, **kwargs: Any) -> Iterator[ServerProcess]:
    """``start_server`` as a context manager that stops it with SIGTERM at the end."""
    server = start_server(tmp_dir, *extra, **kwargs)
    try:
        yield server
    finally:
        server.stop()
