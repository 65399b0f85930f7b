"""Backends of the conformance suite: every test runs against each device URL listed here.

* ``sim``: the simulated coil driver in-process, lockstep on a virtual clock (``sim://?clock=virtual``);
* ``sim-pty``: the same driver behind ``emass sim serve --pty`` in its own process, real time, reached as a
  serial port (the path it prints);
* anything in ``EMASS_CONFORMANCE_URLS`` (comma-separated transport URLs, e.g. the emulated firmware's
  ``emu://...``), so another backend joins without editing this file.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from emass.protocol.messages import Disarm, Estop
from emass.protocol.transport import open_transport
from emass.sim_backend.hostlink import HostLink

sys.path.insert(0, str(Path(__file__).parent))
from conformance_helper import Device  # noqa: E402

BACKENDS = ["sim", "sim-pty"] + [u.strip() for u in os.environ.get("EMASS_CONFORMANCE_URLS", "").split(",")
                                 if u.strip()]


def _start_pty_server() -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "emass.sim_backend.serve", "--pty", "--duration", "300"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _pty_path(proc: subprocess.Popen[str]) -> str:
    assert proc.stdout is not None
    path = proc.stdout.readline().strip()
    if not path.startswith("/dev/"):
        proc.kill()
        raise RuntimeError(f"emass sim serve --pty printed {path!r}; stderr: {proc.stderr.read()}")
    return path


def _stop(proc: subprocess.Popen[str]) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


class _PtyServers:
    """One fresh ``emass sim serve --pty`` per test; the next one starts while a test runs (a server
    takes about a second to build its force tables), so tests do not wait for it."""

    def __init__(self) -> None:
        self._spare: subprocess.Popen[str] | None = None
        self._retired: list[subprocess.Popen[str]] = []

    def take(self) -> tuple[subprocess.Popen[str], str]:
        proc = self._spare or _start_pty_server()
        self._spare = _start_pty_server()
        return proc, _pty_path(proc)

    def retire(self, proc: subprocess.Popen[str]) -> None:
        """Stop a used server without waiting for it to exit (reaped at the end)."""
        proc.terminate()
        self._retired.append(proc)

    def close(self) -> None:
        if self._spare is not None:
            self.retire(self._spare)
            self._spare = None
        for proc in self._retired:
            _stop(proc)
        self._retired.clear()


@pytest.fixture(scope="session")
def pty_servers() -> Iterator[_PtyServers]:
    servers = _PtyServers()
    try:
        yield servers
    finally:
        servers.close()


@pytest.fixture(params=BACKENDS)
def device(request: pytest.FixtureRequest) -> Iterator[Device]:
    """A fresh device (just reset: disarmed, magnets parked) and a host link to it."""
    proc = None
    servers: _PtyServers | None = None
    if request.param == "sim":
        url = "sim://?clock=virtual"
    elif request.param == "sim-pty":
        servers = request.getfixturevalue("pty_servers")
        proc, url = servers.take()
    else:
        url = request.param
    transport = open_transport(url)
    link = HostLink(transport)
    try:
        yield Device(link, request.param)
    finally:
        try:
            # SPEC §6: at the end the host sends ESTOP then DISARM
            link.send(Estop())
            link.send(Disarm())
        finally:
            transport.close()
            if proc is not None and servers is not None:
                servers.retire(proc)
