"""The local control socket: newline-delimited JSON requests and replies on a Unix socket.

A request is one JSON object with an ``op`` and its arguments; the reply is one JSON
object with ``ok`` and either the result or an ``error`` message::

    -> {"op": "cancel", "job": "20261214-101500-a1b2c3"}
    <- {"ok": true, "state": "ABORTED"}

The socket is created with mode 0660, so the service user and its group may use it.
"""

from __future__ import annotations

import json
import os
import socket
import socketserver
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import structlog

log = structlog.get_logger("mlmd.control")

Handler = Callable[[dict[str, Any]], dict[str, Any]]
MAX_REQUEST_BYTES = 1 << 20


class ControlError(Exception):
    """The daemon could not be reached, or answered with an error."""


class _Server(socketserver.ThreadingMixIn, socketserver.UnixStreamServer):
    daemon_threads = True
    handler: Handler


class _Connection(socketserver.StreamRequestHandler):
    server: _Server

    def handle(self) -> None:
        line = self.rfile.readline(MAX_REQUEST_BYTES)
        if not line:
            return
        try:
            request = json.loads(line)
            if not isinstance(request, dict) or not isinstance(request.get("op"), str):
                raise ValueError("a request is a JSON object with a string 'op'")
            reply = {"ok": True, **self.server.handler(request)}
        except Exception as exc:  # every error goes back to the client, none kills the server
            reply = {"ok": False, "error": str(exc) or type(exc).__name__}
        self.wfile.write(json.dumps(reply, default=str).encode() + b"\n")


class ControlServer:
    """Serves the control socket on a background thread."""

    def __init__(self, path: Path, handler: Handler) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        path.unlink(missing_ok=True)  # a stale socket from a killed daemon; the state lock is ours
        old = os.umask(0o117)
        try:
            self._server = _Server(str(path), _Connection)
        finally:
            os.umask(old)
        os.chmod(path, 0o660)
        self._server.handler = handler
        self._thread = threading.Thread(target=self._server.serve_forever, name="control", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self.path.unlink(missing_ok=True)


def call(path: Path, op: str, timeout: float = 30.0, **args: Any) -> dict[str, Any]:
    """Send one request to the daemon and return its reply; raise :class:`ControlError`."""
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
            sock.settimeout(timeout)
            sock.connect(str(path))
            sock.sendall(json.dumps({"op": op, **args}).encode() + b"\n")
            data = b""
            while not data.endswith(b"\n"):
                chunk = sock.recv(65536)
                if not chunk:
                    break
                data += chunk
    except FileNotFoundError:
        raise ControlError(f"no daemon: {path} does not exist (is `mlmd serve` running?)") from None
    except ConnectionRefusedError:
        raise ControlError(f"no daemon listening on {path}") from None
    except PermissionError:
        raise ControlError(f"{path}: permission denied (are you in the service's group?)") from None
    except TimeoutError:
        raise ControlError(f"{path}: the daemon did not answer within {timeout:g} s") from None
    if not data:
        raise ControlError(f"{path}: the daemon closed the connection without answering")
    reply = json.loads(data)
    if not reply.get("ok"):
        raise ControlError(reply.get("error", "unknown error"))
    return reply
