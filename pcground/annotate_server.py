"""The loopback HTTP server behind ``pcground annotate`` (standard library only).

Routes (all on 127.0.0.1):

=================  ======  =========================================================
``/``, ``/app.js``  GET     the page (``pcground/annotate_static``)
``/api/meta``       GET     JSON: file, output, point and ring counts, t1 / t2 / max_gap
``/api/points``     GET     float32 (N, 4): x, y, z, ring (invalid points: NaN xyz)
``/api/labels``     GET     int8 (N,) current labels
``/api/flood``      POST    JSON ``{"seeds": [...], "mode": "add"|"remove", "t1"?, "t2"?,
                            "max_gap"?}`` -> int8 labels after the flood (undoable)
``/api/undo``       POST    -> int8 labels before the last flood
``/api/save``       POST    writes the labels atomically to the output -> JSON
=================  ======  =========================================================

The output file may not be the cloud file or the labels file the session started from.
Requests are checked as :func:`make_server` says (Host, Origin, JSON, session token, sizes).
"""

from __future__ import annotations

import hmac
import json
import logging
import math
import secrets
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path

import numpy as np

from . import io
from .annotate import FloodIndex, flood

log = logging.getLogger(__name__)

__all__ = ["AnnotationSession", "make_server"]

#: Largest accepted request body, bytes (a flood of every point of a 2M-point cloud fits).
MAX_BODY = 16 << 20
#: Socket timeout of a request, seconds (a client that stops sending is dropped after it).
TIMEOUT_S = 15.0
MAX_UNDO = 50


class AnnotationSession:
    """State of one annotation: the cloud, its flood index, labels, undo stack, output."""

    def __init__(self, cloud_path, out, *, labels=None, sensor="auto", xyz_only=None,
                 t1=0.03, t2=0.07, max_gap=1.0) -> None:
        self.cloud_path = Path(cloud_path)
        self.out = Path(out)
        self.labels_path = Path(labels) if labels else None
        protected = [self.cloud_path] + ([self.labels_path] if self.labels_path else [])
        for p in protected:
            if self.out.resolve() == p.resolve():
                raise ValueError(f"--out {self.out} would overwrite the input {p}")
        self.cloud = io.read_cloud(self.cloud_path, xyz_only=xyz_only)
        self.index = FloodIndex(self.cloud, sensor)
        n = len(self.cloud)
        if self.labels_path:
            lab = io.read_labels(self.labels_path, n)
        else:
            lab = np.zeros(n, dtype=np.int8)
        self.labels = lab.astype(np.int8)
        self.undo: list[np.ndarray] = []
        self.t1, self.t2, self.max_gap = float(t1), float(t2), float(max_gap)
        self.lock = threading.Lock()

    def meta(self) -> dict:
        return {"file": self.cloud_path.name, "out": str(self.out), "n": len(self.cloud),
                "n_rings": self.index.n_rings, "t1": self.t1, "t2": self.t2,
                "max_gap": self.max_gap, "ground": int((self.labels == 1).sum())}

    def points(self) -> bytes:
        pts = np.empty((len(self.cloud), 4), dtype="<f4")
        pts[:, :3] = self.cloud.xyz
        pts[~self.cloud.valid, :3] = np.nan
        pts[:, 3] = self.index.rings
        return pts.tobytes()

    def apply_flood(self, seeds, mode: str, t1=None, t2=None, max_gap=None) -> np.ndarray:
        with self.lock:
            t1 = self.t1 if t1 is None else float(t1)
            t2 = self.t2 if t2 is None else float(t2)
            gap = self.max_gap if max_gap is None else float(max_gap)
            new = flood(self.cloud, np.asarray(seeds, dtype=np.int64), t1, t2, gap, mode,
                        self.labels, index=self.index)
            self.undo.append(self.labels)
            del self.undo[:-MAX_UNDO]
            self.labels = new
            return new

    def undo_last(self) -> np.ndarray:
        with self.lock:
            if self.undo:
                self.labels = self.undo.pop()
            return self.labels

    def save(self) -> dict:
        with self.lock:
            io.write_labels(self.out, self.labels, protect=(self.cloud_path, self.labels_path))
            return {"path": str(self.out), "ground": int((self.labels == 1).sum()),
                    "n": int(self.labels.size)}


def _static(name: str) -> bytes:
    return resources.files("pcground").joinpath("annotate_static", name).read_bytes()


def make_server(session: AnnotationSession, port: int = 0) -> ThreadingHTTPServer:
    """An HTTP server for ``session`` on 127.0.0.1 (``port`` 0: any free port).

    Hardened for a loopback tool that a browser talks to (see docs/reliability.md):

    * the ``Host`` header must name the address served (``127.0.0.1:PORT`` or
      ``localhost:PORT``): a DNS-rebinding page gets 403, never the cloud;
    * state-changing requests (POST) need ``Content-Type: application/json``, an ``Origin``
      that is this server (or none) and the per-session token the page carries
      (``X-Pcground-Token``; ``server.token``), so a cross-site form or ``fetch`` cannot flood
      or overwrite the labels;
    * bodies are bounded (:data:`MAX_BODY`), sockets time out (:data:`TIMEOUT_S`), and every
      bad request gets a JSON error (400, 403, 404, 411, 413, 415, 500), never a dropped
      connection.
    """
    token = secrets.token_urlsafe(24)
    allowed_hosts: set[str] = set()
    allowed_origins: set[str] = set()

    class Handler(BaseHTTPRequestHandler):
        server_version = "pcground-annotate"
        timeout = TIMEOUT_S
        protocol_version = "HTTP/1.0"

        def log_message(self, fmt, *args):  # route the access log to logging
            log.debug("%s - %s", self.address_string(), fmt % args)

        def _send(self, body: bytes, ctype: str, status=HTTPStatus.OK):
            self.send_response(status)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.send_header("X-Content-Type-Options", "nosniff")
            self.end_headers()
            self.wfile.write(body)

        def _json(self, obj, status=HTTPStatus.OK):
            self._send(json.dumps(obj).encode(), "application/json", status)

        def _error(self, status, msg):
            self._json({"error": msg, "status": int(status)}, status)

        def send_error(self, code, message=None, explain=None):  # noqa: D401 - stdlib API
            # malformed request lines, unsupported methods ...: JSON like every other error
            try:
                self._error(code, message or HTTPStatus(code).phrase)
            except (OSError, ValueError):  # pragma: no cover - the client went away
                pass

        def _host_ok(self) -> bool:
            host = (self.headers.get("Host") or "").strip().lower()
            if host in allowed_hosts:
                return True
            self._error(HTTPStatus.FORBIDDEN, f"Host {host!r} is not the address served")
            return False

        def do_GET(self):  # noqa: N802 - http.server API
            if not self._host_ok():
                return None
            path = self.path.split("?", 1)[0]
            if path in ("/", "/index.html"):
                page = _static("index.html").replace(
                    b'<meta charset="utf-8">',
                    b'<meta charset="utf-8">\n<meta name="pcground-token" content="'
                    + token.encode() + b'">', 1)
                return self._send(page, "text/html; charset=utf-8")
            if path == "/app.js":
                return self._send(_static("app.js"), "text/javascript; charset=utf-8")
            if path == "/api/meta":
                return self._json(session.meta())
            if path == "/api/points":
                return self._send(session.points(), "application/octet-stream")
            if path == "/api/labels":
                return self._send(session.labels.tobytes(), "application/octet-stream")
            return self._error(HTTPStatus.NOT_FOUND, f"no such resource {path}")

        def _body(self):
            """The JSON body, or None after an error reply."""
            ctype = (self.headers.get("Content-Type") or "").split(";")[0].strip().lower()
            if ctype != "application/json":
                self._error(HTTPStatus.UNSUPPORTED_MEDIA_TYPE,
                            "POST bodies must be Content-Type: application/json")
                return None
            origin = self.headers.get("Origin")
            if origin is not None and origin.strip().lower() not in allowed_origins:
                self._error(HTTPStatus.FORBIDDEN, f"cross-origin request from {origin!r}")
                return None
            if not hmac.compare_digest(self.headers.get("X-Pcground-Token", ""), token):
                self._error(HTTPStatus.FORBIDDEN, "missing or wrong session token "
                                                  "(reload the page)")
                return None
            raw_len = self.headers.get("Content-Length")
            if raw_len is None:
                self._error(HTTPStatus.LENGTH_REQUIRED, "Content-Length required")
                return None
            try:
                length = int(raw_len)
            except ValueError:
                length = -1
            if length < 0:
                self._error(HTTPStatus.BAD_REQUEST, f"bad Content-Length {raw_len!r}")
                return None
            if length > MAX_BODY:
                self._error(HTTPStatus.REQUEST_ENTITY_TOO_LARGE,
                            f"request body over {MAX_BODY} bytes")
                return None
            raw = self.rfile.read(length) if length else b""
            if len(raw) != length:
                self._error(HTTPStatus.BAD_REQUEST, "request body shorter than its "
                                                    "Content-Length")
                return None
            try:
                return json.loads(raw or b"{}")
            except (ValueError, RecursionError):
                self._error(HTTPStatus.BAD_REQUEST, "body is not JSON (or nested too deep)")
                return None

        def do_POST(self):  # noqa: N802 - http.server API
            if not self._host_ok():
                return None
            path = self.path.split("?", 1)[0]
            if path not in ("/api/flood", "/api/undo", "/api/save"):
                return self._error(HTTPStatus.NOT_FOUND, f"no such resource {path}")
            body = self._body()
            if body is None:
                return None
            try:
                if path == "/api/flood":
                    seeds, mode, t1, t2, gap = _flood_args(body, len(session.cloud))
                    lab = session.apply_flood(seeds, mode, t1, t2, gap)
                    return self._send(lab.tobytes(), "application/octet-stream")
                if path == "/api/undo":
                    return self._send(session.undo_last().tobytes(), "application/octet-stream")
                return self._json(session.save())
            except (ValueError, TypeError, OverflowError) as err:
                return self._error(HTTPStatus.BAD_REQUEST, str(err))
            except OSError as err:
                return self._error(HTTPStatus.INTERNAL_SERVER_ERROR, f"could not save: {err}")
            except Exception as err:  # never drop the connection
                log.exception("annotation request failed")
                return self._error(HTTPStatus.INTERNAL_SERVER_ERROR,
                                   f"{type(err).__name__}: {err}")

    server = ThreadingHTTPServer(("127.0.0.1", int(port)), Handler)
    served = server.server_address[1]
    allowed_hosts.update({f"127.0.0.1:{served}", f"localhost:{served}"})
    allowed_origins.update({f"http://127.0.0.1:{served}", f"http://localhost:{served}"})
    server.token = token
    server.daemon_threads = True
    return server


def _number(body: dict, key: str):
    v = body.get(key)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
            or not 0 < v < 1e3:
        raise ValueError(f"{key} must be a positive number of metres, got {v!r}")
    return float(v)


def _flood_args(body, n: int):
    """Validated ``/api/flood`` arguments: seeds (int64), mode, t1, t2, max_gap."""
    if not isinstance(body, dict) or not isinstance(body.get("seeds"), list):
        raise ValueError("flood needs {'seeds': [point indices], 'mode': 'add' | 'remove'}")
    seeds = body["seeds"]
    if len(seeds) > n:
        raise ValueError(f"{len(seeds)} seeds for {n} points")
    for s in seeds:
        if isinstance(s, bool) or not isinstance(s, int) or not 0 <= s < n:
            raise ValueError(f"seed {s!r} is not a point index in [0, {n})")
    mode = body.get("mode", "add")
    if mode not in ("add", "remove"):
        raise ValueError(f"mode must be 'add' or 'remove', got {mode!r}")
    return (np.asarray(seeds, dtype=np.int64), mode, _number(body, "t1"), _number(body, "t2"),
            _number(body, "max_gap"))
