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
"""

from __future__ import annotations

import json
import logging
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

MAX_BODY = 64 << 20
MAX_UNDO = 50


class AnnotationSession:
    """State of one annotation: the cloud, its flood index, labels, undo stack, output."""

    def __init__(self, cloud_path, out, *, labels=None, sensor="HDL-64E", xyz_only=False,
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
    """An HTTP server for ``session`` on 127.0.0.1 (``port`` 0: any free port)."""

    class Handler(BaseHTTPRequestHandler):
        server_version = "pcground-annotate"

        def log_message(self, fmt, *args):  # route the access log to logging
            log.debug("%s - %s", self.address_string(), fmt % args)

        def _send(self, body: bytes, ctype: str, status=HTTPStatus.OK):
            self.send_response(status)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def _json(self, obj, status=HTTPStatus.OK):
            self._send(json.dumps(obj).encode(), "application/json", status)

        def _error(self, status, msg):
            self._json({"error": msg}, status)

        def do_GET(self):  # noqa: N802 - http.server API
            path = self.path.split("?", 1)[0]
            if path in ("/", "/index.html"):
                return self._send(_static("index.html"), "text/html; charset=utf-8")
            if path == "/app.js":
                return self._send(_static("app.js"), "text/javascript; charset=utf-8")
            if path == "/api/meta":
                return self._json(session.meta())
            if path == "/api/points":
                return self._send(session.points(), "application/octet-stream")
            if path == "/api/labels":
                return self._send(session.labels.tobytes(), "application/octet-stream")
            return self._error(HTTPStatus.NOT_FOUND, f"no such resource {path}")

        def do_POST(self):  # noqa: N802 - http.server API
            path = self.path.split("?", 1)[0]
            try:
                length = int(self.headers.get("Content-Length", "0"))
            except ValueError:
                return self._error(HTTPStatus.BAD_REQUEST, "bad Content-Length")
            if length > MAX_BODY:
                return self._error(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, "request too large")
            raw = self.rfile.read(length) if length else b"{}"
            try:
                body = json.loads(raw or b"{}")
            except json.JSONDecodeError:
                return self._error(HTTPStatus.BAD_REQUEST, "body is not JSON")
            try:
                if path == "/api/flood":
                    if not isinstance(body, dict) or not isinstance(body.get("seeds"), list):
                        raise ValueError("flood needs {'seeds': [point indices], 'mode': ...}")
                    lab = session.apply_flood(body["seeds"], body.get("mode", "add"),
                                              body.get("t1"), body.get("t2"),
                                              body.get("max_gap"))
                    return self._send(lab.tobytes(), "application/octet-stream")
                if path == "/api/undo":
                    return self._send(session.undo_last().tobytes(), "application/octet-stream")
                if path == "/api/save":
                    return self._json(session.save())
            except (ValueError, TypeError) as err:
                return self._error(HTTPStatus.BAD_REQUEST, str(err))
            except OSError as err:
                return self._error(HTTPStatus.INTERNAL_SERVER_ERROR, f"could not save: {err}")
            return self._error(HTTPStatus.NOT_FOUND, f"no such resource {path}")

    return ThreadingHTTPServer(("127.0.0.1", int(port)), Handler)
