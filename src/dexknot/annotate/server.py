"""The annotation web server: one page, a small JSON API, loopback only.

Routes (``<id>`` is a video id found in the recordings folder; anything else is 404, so no
request reaches a file outside it):

- ``GET /``, ``GET /static/<name>``: the page and its script and style (package data);
- ``GET /api/state``: recordings, how many are annotated, the keypoint legend;
- ``GET /api/recording/<id>``: image size, the saved annotation, the proposal if any;
- ``GET /api/recording/<id>/rgb.png`` and ``/depth.png`` (colour-mapped, missing depth magenta);
- ``POST /api/recording/<id>/check`` ``{"keypoints"}``: which points fall on missing depth;
- ``POST /api/recording/<id>/propose`` ``{"box"}``: a new proposal, segmentation prompted by the box;
- ``POST /api/recording/<id>/save`` ``{"keypoints", "box"?}``: validate and write atomically.

Requests whose ``Host`` header is not this server's loopback address are refused (a web
page elsewhere cannot reach it through DNS rebinding). A POST must be ``Content-Type:
application/json`` (which a cross-site page cannot send without a CORS preflight, never
answered here) and, where the browser names one, come from this server's own ``Origin``:
otherwise any page open in the browser could overwrite ``annotations.json`` with a
``text/plain`` form post. Bodies with ``NaN``/``Infinity`` are refused, and a box must be four
finite pixel coordinates inside the image (a saved ``Infinity`` box made the recording unloadable).
"""

from __future__ import annotations

import json
import logging
import threading
from dataclasses import dataclass
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any
from urllib.parse import unquote, urlsplit

import cv2
import numpy as np

from dexknot.annotate.proposals import Proposer, ProposalError, propose
from dexknot.annotate.recordings import FirstFrame, RecordingSet
from dexknot.config.perception import KeypointParams
from dexknot.core.keypoints import KEYPOINT_NAMES
from dexknot.io.recording import RecordingError
from dexknot.perception.geometry import lookup_depth

log = logging.getLogger(__name__)

LOOPBACK = "127.0.0.1"  # the page edits local files: never listen beyond this machine
STATIC_FILES = {"index.html": "text/html; charset=utf-8", "app.js": "text/javascript; charset=utf-8",
                "style.css": "text/css; charset=utf-8"}
MAX_BODY_BYTES = 1 << 16  # an annotation is a few hundred bytes
MISSING_DEPTH_BGR = (255, 0, 255)


@dataclass
class AnnotationSession:
    """What the handlers share: the recordings, the optional proposer, the knobs."""

    recordings: RecordingSet
    proposer: Proposer | None
    keypoints: KeypointParams
    move_threshold_px: float

    def __post_init__(self) -> None:
        self._proposals: dict[str, dict[str, Any]] = {}
        self._lock = threading.Lock()

    def proposal(self, frame: FirstFrame) -> dict[str, Any] | None:
        """The proposal shown for ``frame``: the one saved with its annotation, else (for a
        recording not yet annotated) a new one from the encoder; None without either."""
        with self._lock:
            if frame.video_id in self._proposals:
                return self._proposals[frame.video_id]
        saved = (frame.annotation_json or {}).get("proposal")
        if saved is not None:
            return saved
        if frame.annotations is not None or self.proposer is None:
            return None
        with self._lock:
            if frame.video_id not in self._proposals:
                try:
                    self._proposals[frame.video_id] = propose(self.proposer, frame).to_json(self.proposer.source)
                except ProposalError as exc:
                    log.warning("%s", exc)
                    self._proposals[frame.video_id] = {"error": str(exc)}
            return self._proposals[frame.video_id]

    @staticmethod
    def checked_box(frame: FirstFrame, box: Any) -> list[float]:
        """``box`` as [u0, v0, u1, v1] pixels inside ``frame``'s image; ValueError naming what is wrong."""
        intr = frame.meta.intrinsics
        values = np.asarray(box, np.float64) if isinstance(box, list) and \
            all(isinstance(v, int | float) and not isinstance(v, bool) for v in box) else np.zeros(0)
        if values.shape != (4,) or not np.isfinite(values).all() or \
                not (values[0] < values[2] and values[1] < values[3]):
            raise ValueError(f"box: expected [u0, v0, u1, v1] with u0 < u1 and v0 < v1, got {box!r}")
        if values.min() < 0 or values[2] > intr.width or values[3] > intr.height:
            raise ValueError(f"box: {values.tolist()} is outside the {intr.width} x {intr.height} image")
        return values.tolist()

    def repropose(self, frame: FirstFrame, box: Any) -> dict[str, Any]:
        """A new proposal for ``frame`` with the segmentation prompted by ``box`` (u0, v0, u1, v1);
        it replaces the one shown (and the one a save compares against).

        Raises ValueError for a malformed box and :class:`ProposalError` without encoder or cloud.
        """
        intr = frame.meta.intrinsics
        values = np.clip(self.checked_box(frame, box), 0,
                         [intr.width - 1, intr.height - 1, intr.width - 1, intr.height - 1])
        if self.proposer is None:
            raise ProposalError("no encoder: start with --encoder models/encoder for proposals")
        with self._lock:
            proposal = propose(self.proposer, frame, box=tuple(float(v) for v in values)).to_json(self.proposer.source)
            self._proposals[frame.video_id] = proposal
        return proposal

    def missing_depth(self, frame: FirstFrame, keypoints: Any) -> list[int]:
        """Indices of the given points (placed ones; null entries skipped) without robust depth."""
        indexed = [(i, p) for i, p in enumerate(keypoints or []) if p is not None]
        if not indexed:
            return []
        pts = np.asarray([p for _, p in indexed], np.float64).reshape(-1, 2)
        _, ok = lookup_depth(frame.depth, pts, frame.meta.depth_scale, self.keypoints.depth_window_radius,
                             self.keypoints.depth_min_valid)
        return [i for (i, _), good in zip(indexed, ok) if not good]

    def state(self) -> dict[str, Any]:
        ids = self.recordings.ids
        done = [self.recordings.is_annotated(v) for v in ids]
        return {"recordings": [{"id": v, "done": d} for v, d in zip(ids, done)], "done": int(sum(done)),
                "total": len(ids), "keypoint_names": list(KEYPOINT_NAMES),
                "encoder": self.proposer.source if self.proposer else None,
                "move_threshold_px": self.move_threshold_px, "effort": self.recordings.effort()}


def depth_overlay_png(frame: FirstFrame) -> bytes:
    """Colour-mapped depth (near = red .. far = blue, robust 1-99 % range), missing depth magenta."""
    depth = frame.depth.astype(np.float32)
    valid = depth > 0
    lo, hi = np.percentile(depth[valid], [1, 99]) if valid.any() else (0.0, 1.0)
    scaled = np.clip((depth - lo) / max(float(hi - lo), 1.0), 0.0, 1.0)
    image = cv2.applyColorMap(((1.0 - scaled) * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    image[~valid] = MISSING_DEPTH_BGR
    return cv2.imencode(".png", image)[1].tobytes()


def rgb_png(frame: FirstFrame) -> bytes:
    return cv2.imencode(".png", cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))[1].tobytes()


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a number JSON allows")


class AnnotationHandler(BaseHTTPRequestHandler):
    """Serves one :class:`AnnotationSession` (``server.session``)."""

    server: AnnotationServer

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 (the base class's name)
        log.debug("%s - %s", self.address_string(), format % args)

    # -- responses --------------------------------------------------------------------
    def _send(self, status: int, body: bytes, content_type: str) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        self.wfile.write(body)

    def _json(self, obj: Any, status: int = HTTPStatus.OK) -> None:
        self._send(status, json.dumps(obj).encode(), "application/json")

    def _error(self, status: int, message: str) -> None:
        self._json({"error": message}, status)

    def _host_ok(self) -> bool:
        port = self.server.server_address[1]
        return self.headers.get("Host", "") in {f"{LOOPBACK}:{port}", f"localhost:{port}"}

    def _same_origin_json(self) -> str | None:
        """Why a POST is refused as possibly cross-site, or None."""
        port = self.server.server_address[1]
        content_type = self.headers.get("Content-Type", "").split(";")[0].strip().lower()
        if content_type != "application/json":
            return f"expected Content-Type application/json, got {content_type or 'none'!r}"
        origin = self.headers.get("Origin")
        if origin is not None and origin not in {f"http://{LOOPBACK}:{port}", f"http://localhost:{port}"}:
            return f"cross-origin request from {origin!r} refused"
        if self.headers.get("Sec-Fetch-Site", "same-origin") not in ("same-origin", "none"):
            return f"cross-site request refused (Sec-Fetch-Site {self.headers['Sec-Fetch-Site']})"
        return None

    def _route(self) -> tuple[list[str], FirstFrame | None] | None:
        """Path parts and, for /api/recording/<id>/..., the recording; None after an error reply."""
        if not self._host_ok():
            self._error(HTTPStatus.FORBIDDEN, "requests must address this server on the loopback interface")
            return None
        parts = [unquote(p) for p in urlsplit(self.path).path.split("/") if p]
        if len(parts) >= 3 and parts[:2] == ["api", "recording"]:
            if parts[2] not in self.server.session.recordings.paths:
                self._error(HTTPStatus.NOT_FOUND, f"no recording {parts[2]!r} in the recordings folder")
                return None
            try:
                return parts, self.server.session.recordings.get(parts[2])
            except RecordingError as exc:
                self._error(HTTPStatus.UNPROCESSABLE_ENTITY, str(exc))
                return None
        return parts, None

    # -- methods ----------------------------------------------------------------------
    def do_GET(self) -> None:  # noqa: N802 (http.server's naming)
        routed = self._route()
        if routed is None:
            return
        parts, frame = routed
        session = self.server.session
        if parts in ([], ["index.html"]):
            self._static("index.html")
        elif len(parts) == 2 and parts[0] == "static" and parts[1] in STATIC_FILES:
            self._static(parts[1])
        elif parts == ["api", "state"]:
            self._json(session.state())
        elif frame is not None and len(parts) == 3:
            ann = frame.annotations
            self._json({"id": frame.video_id, "width": frame.meta.intrinsics.width,
                        "height": frame.meta.intrinsics.height, "deformation": frame.meta.deformation,
                        "bag_id": frame.meta.bag_id,
                        "annotations": None if ann is None else {"keypoints": ann.keypoints_xy.tolist(),
                                                                 "box": ann.box},
                        "proposal": session.proposal(frame)})
        elif frame is not None and parts[3:] == ["rgb.png"]:
            self._send(HTTPStatus.OK, rgb_png(frame), "image/png")
        elif frame is not None and parts[3:] == ["depth.png"]:
            self._send(HTTPStatus.OK, depth_overlay_png(frame), "image/png")
        else:
            self._error(HTTPStatus.NOT_FOUND, "not found")

    def do_POST(self) -> None:  # noqa: N802
        routed = self._route()
        if routed is None:
            return
        parts, frame = routed
        if frame is None or len(parts) != 4 or parts[3] not in ("check", "propose", "save"):
            self._error(HTTPStatus.NOT_FOUND, "not found")
            return
        refused = self._same_origin_json()
        if refused is not None:
            log.warning("annotation page: %s", refused)
            self._error(HTTPStatus.FORBIDDEN, refused)
            return
        try:
            length = int(self.headers.get("Content-Length") or 0)
        except ValueError:
            length = -1
        if not 0 < length <= MAX_BODY_BYTES:
            self._error(HTTPStatus.BAD_REQUEST, f"expected a JSON body of 1..{MAX_BODY_BYTES} bytes")
            return
        try:
            body = json.loads(self.rfile.read(length), parse_constant=_no_constant)
        except (json.JSONDecodeError, UnicodeDecodeError, ValueError) as exc:
            self._error(HTTPStatus.BAD_REQUEST, f"body is not valid JSON ({exc})")
            return
        if not isinstance(body, dict):
            self._error(HTTPStatus.BAD_REQUEST, "expected a JSON object with 'keypoints'")
            return
        session = self.server.session
        try:
            if parts[3] == "check":
                self._json({"missing_depth": session.missing_depth(frame, body.get("keypoints"))})
                return
            if parts[3] == "propose":
                self._json({"proposal": session.repropose(frame, body.get("box"))})
                return
            if body.get("box") is not None:
                body = {**body, "box": session.checked_box(frame, body["box"])}
            proposal = session.proposal(frame)
            usable = proposal if proposal is not None and "keypoints" in proposal else None
            saved = session.recordings.save(frame.video_id, body, usable, session.move_threshold_px)
        except ProposalError as exc:
            self._error(HTTPStatus.CONFLICT, str(exc))
            return
        except (RecordingError, TypeError, ValueError) as exc:
            self._error(HTTPStatus.BAD_REQUEST, str(exc))
            return
        state = session.state()
        log.info("saved %s", saved.annotations_path)
        self._json({"saved": str(saved.annotations_path), "done": state["done"], "total": state["total"],
                    "effort": state["effort"],
                    "missing_depth": session.missing_depth(saved, body.get("keypoints")),
                    "proposal": (saved.annotation_json or {}).get("proposal")})

    def _static(self, name: str) -> None:
        body = resources.files("dexknot.annotate").joinpath("static", name).read_bytes()
        self._send(HTTPStatus.OK, body, STATIC_FILES[name])


class AnnotationServer(ThreadingHTTPServer):
    """A threading HTTP server on 127.0.0.1 serving an :class:`AnnotationSession`."""

    daemon_threads = True

    def __init__(self, session: AnnotationSession, port: int = 0):
        self.session = session
        super().__init__((LOOPBACK, port), AnnotationHandler)

    @property
    def url(self) -> str:
        return f"http://{LOOPBACK}:{self.server_address[1]}/"
