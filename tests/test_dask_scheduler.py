"""--scheduler naming something that is not a Dask scheduler ends within the connect timeout
with a one-line bad-input error: a port that accepts and never answers (Client(timeout=...)
waited for ever there), an HTTP-like server whose reply reads as an exabyte frame, a closed port.
A real scheduler still connects."""

from __future__ import annotations

import socket
import threading
import time

import pytest

from sloshplan.errors import SceneError
from sloshplan.pipeline import runner

pytest.importorskip("distributed")

TIMEOUT_S = 2.0
"""The connect timeout the cases run with (the default is DASK_CONNECT_TIMEOUT_S)."""
ENDS_WITHIN_S = 20.0
"""A refused connection ends well within this (the timeout plus start-up, on a loaded machine)."""


class _Server:
    """A TCP server on localhost that accepts connections and, when `reply` is given, sends it
    to each (else says nothing); closed on exit."""

    def __init__(self, reply: bytes | None) -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(8)
        self.reply, self.conns = reply, []
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    @property
    def address(self) -> str:
        return f"tcp://127.0.0.1:{self.sock.getsockname()[1]}"

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self.conns.append(conn)
            if self.reply is not None:
                conn.sendall(self.reply)

    def __enter__(self) -> "_Server":
        return self

    def __exit__(self, *exc) -> None:
        self.sock.close()
        for conn in self.conns:
            conn.close()


def _refused(monkeypatch, address: str) -> SceneError:
    monkeypatch.setattr(runner, "DASK_CONNECT_TIMEOUT_S", TIMEOUT_S)
    t0 = time.monotonic()
    with pytest.raises(SceneError) as err:
        with runner.open_runner(2, address, jobs=1):
            pass
    assert time.monotonic() - t0 < ENDS_WITHIN_S
    assert err.value.key == "--scheduler" and address in str(err.value)
    assert len(err.value.one_line().splitlines()) == 1
    return err.value


@pytest.mark.parametrize("reply", [None, b"HTTP/1.0 400 Bad Request\r\nContent-Length: 0\r\n\r\n"],
                         ids=["silent", "http"])
def test_a_server_that_is_not_a_dask_scheduler_is_bad_input_within_the_timeout(monkeypatch, reply):
    with _Server(reply) as server:
        _refused(monkeypatch, server.address)


def test_a_closed_port_is_bad_input_within_the_timeout(monkeypatch):
    with _Server(None) as server:
        address = server.address
    _refused(monkeypatch, address)


@pytest.mark.slow
def test_a_real_scheduler_connects(monkeypatch):
    from distributed import LocalCluster

    monkeypatch.setattr(runner, "DASK_CONNECT_TIMEOUT_S", 30.0)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        with runner.open_runner(1, cluster.scheduler_address, jobs=1) as run:
            assert run.executor.submit(sum, [1, 2, 3]).result(timeout=60) == 6
