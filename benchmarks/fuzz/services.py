"""Loopback servers that a ``--scheduler`` address can point at by mistake: a web server
(the Dask dashboard), one that accepts and never answers, one that answers garbage, and
a port where nothing listens. They run in daemon threads of the campaign process."""

from __future__ import annotations

import contextlib
import http.server
import random
import socket
import threading


class _Quiet(http.server.BaseHTTPRequestHandler):
    def do_GET(self) -> None:  # noqa: N802 - the http.server hook name
        body = b"<html><body>dashboard</body></html>"
        self.send_response(200)
        self.send_header("Content-Type", "text/html")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args) -> None:
        pass


def _serve_forever(listener: socket.socket, handle) -> None:
    while True:
        try:
            connection, _ = listener.accept()
        except OSError:
            return
        threading.Thread(target=handle, args=(connection,), daemon=True).start()


def _silent(connection: socket.socket) -> None:
    # Hold the connection open and read whatever comes; never answer.
    with contextlib.suppress(OSError), connection:
        while connection.recv(65536):
            pass


def _garbage(connection: socket.socket) -> None:
    rng = random.Random(7)
    with contextlib.suppress(OSError), connection:
        connection.sendall(bytes(rng.randrange(256) for _ in range(4096)))
        connection.settimeout(30)
        while connection.recv(65536):
            pass


def _listener() -> socket.socket:
    listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    listener.bind(("127.0.0.1", 0))
    listener.listen(16)
    return listener


class Services:
    """Started on first use; ``addresses()`` names each by kind."""

    def __init__(self) -> None:
        self._addresses: dict[str, str] | None = None
        self._keep: list = []

    def addresses(self) -> dict[str, str]:
        if self._addresses is None:
            self._addresses = self._start()
        return self._addresses

    def _start(self) -> dict[str, str]:
        web = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Quiet)
        web.daemon_threads = True
        threading.Thread(target=web.serve_forever, daemon=True).start()
        silent, garbage = _listener(), _listener()
        for listener, handle in ((silent, _silent), (garbage, _garbage)):
            threading.Thread(target=_serve_forever, args=(listener, handle), daemon=True).start()
        # A port that was free a moment ago: connecting is refused.
        probe = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        probe.bind(("127.0.0.1", 0))
        refused = probe.getsockname()[1]
        probe.close()
        self._keep = [web, silent, garbage]
        return {
            "http": f"tcp://127.0.0.1:{web.server_address[1]}",
            "silent": f"tcp://127.0.0.1:{silent.getsockname()[1]}",
            "garbage": f"tcp://127.0.0.1:{garbage.getsockname()[1]}",
            "refused": f"tcp://127.0.0.1:{refused}",
        }

    def close(self) -> None:
        for item in self._keep:
            with contextlib.suppress(Exception):
                if isinstance(item, socket.socket):
                    item.close()
                else:
                    item.shutdown()
        self._keep = []
