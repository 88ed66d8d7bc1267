"""The robot runtime (``dexknot serve``): one process that loads a verified bundle and serves the policy.

Two listeners, both bound to 127.0.0.1 unless an address is given:

- ``port``: the openpi websocket policy protocol (:mod:`dexknot.runtime.protocol`). On connect
  the server sends an msgpack metadata map; each binary frame is an observation and gets a
  binary reply with the action chunk; a bad frame gets a text frame with the reason and the
  connection is closed with code 1011 (other connections are unaffected). Frames are decoded
  and checked on decode threads, never on the event loop, after a structural check of their
  headers (:func:`dexknot.runtime.protocol.check_structure`), so one hostile frame cannot stall
  the other robots. Admission (:mod:`dexknot.runtime.scheduler`): at most ``max_sessions``
  connections (one more gets HTTP 503 with the reason at the handshake); a running episode's
  step goes before every episode start; an episode start beyond ``max_pending_starts``
  waiting ones gets a text reason and close code 1013 (try again later). ``GET /healthz``
  on the same port answers 200 with a JSON status (active version, sessions, holds, queues,
  resident memory).
- ``deploy_port``: HTTP. ``PUT /deploy`` (body: the bundle as a tar), ``POST /rollback`` and
  ``POST /reload`` (serve the folder's ``current``, after a local or ssh push) need ``Authorization: Bearer <token>`` (token from the environment or a token file; 401
  otherwise); ``GET /status`` is open. An upload is unpacked into ``staging/`` (plain files
  only), verified (every sha256), loaded and warmed up; only then it becomes ``current`` on
  disk and the active bundle in memory. Sessions switch at their next episode start. An
  upload that fails anywhere leaves the active bundle untouched; one cut off (a killed
  process) stays in ``staging/`` and is discarded at the next start.
"""

from __future__ import annotations

import asyncio
import gc
import hmac
import os
import json
import logging
import shutil
import tarfile
import threading
import time
import weakref
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import torch
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from dexknot.core.errors import DexKnotError
from dexknot.core.joints import N_JOINTS
from dexknot.deploy.bundle import BundleError, load_bundle, verify_bundle, warm_up
from dexknot.deploy.releases import ReleaseStore
from dexknot.runtime.protocol import ProtocolError, packb, parse_observation, unpackb
from dexknot.runtime.scheduler import InferenceScheduler, Overloaded
from dexknot.runtime.session import ActiveBundle, PolicyPool, PolicySession

log = logging.getLogger(__name__)

ERROR_CLOSE_CODE = 1011  # "internal error" in RFC 6455; the openpi client's error convention
BUSY_CLOSE_CODE = 1013  # "try again later" in RFC 6455: an episode start refused under overload
DECODE_THREADS = 2  # decoding is a copy of the frame's buffers (~1 ms at 640x480): two keep up with any load
UPLOAD_CHUNK = 1 << 20
DEPLOY_SOCKET_TIMEOUT_S = 30.0  # a silent deploy client loses its connection (and its thread) after this
DEPLOY_CONNECTIONS = 4  # deploy-port connections served at once; one more gets 503 at once
# After a 401, at most this much of the refused body is read (and dropped) for at most this long, so
# that a client still sending sees the answer rather than a reset; never the 2 GiB it may announce.
REFUSED_BODY_DRAIN = 16 * 1024 * 1024
REFUSED_DRAIN_S = 2.0


class RuntimeStartError(DexKnotError, RuntimeError):
    """The runtime has no bundle it can serve (names what failed)."""


@dataclass(frozen=True)
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 8000
    deploy_port: int = 8001
    inference_threads: int = 2
    torch_threads: int = 1
    max_sessions: int = 16
    max_pending_starts: int = 4
    max_message_bytes: int = 16 * 1024 * 1024
    max_upload_bytes: int = 2 * 1024 * 1024 * 1024
    keep_releases: int = 3
    token: str | None = None
    seed: int = 0


def resident_mb() -> float | None:
    """This process's resident memory (MB) from ``/proc/self/statm``; None where there is no /proc."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
    except (OSError, IndexError, ValueError):
        return None
    return round(pages * os.sysconf("SC_PAGE_SIZE") / 1e6, 1)


def prepare(path: str | Path, copies: int) -> ActiveBundle:
    """Verify, load and warm up the bundle folder ``path``; raises BundleError."""
    bundle = load_bundle(path)
    seconds = warm_up(bundle)
    log.info("bundle %s loaded and warmed up (%.0f ms)", bundle.version, 1e3 * seconds)
    return ActiveBundle(bundle, PolicyPool(bundle.policy, copies))


def safe_extract(tar_path: Path, into: Path) -> None:
    """Unpack plain files and folders only (no links, devices, absolute or escaping paths)."""
    try:
        with tarfile.open(tar_path, mode="r:") as tar:
            for member in tar.getmembers():
                if not (member.isfile() or member.isdir()):
                    raise BundleError(f"upload: entry {member.name!r} is not a plain file or folder")
            tar.extractall(into, filter="data")
    except (tarfile.TarError, OSError) as exc:
        raise BundleError(f"upload: not a readable tar ({exc})") from None


class Runtime:
    """The runtime's state: the bundle store, the active bundle, sessions (see the module docstring)."""

    def __init__(self, bundle_path: str | Path, config: ServerConfig) -> None:
        self.config = config
        path = Path(bundle_path)
        self.store = ReleaseStore(path) if ReleaseStore.is_store(path) else None
        self._lock = threading.Lock()
        self._deploy_lock = threading.Lock()
        self._deploy_slots = threading.BoundedSemaphore(DEPLOY_CONNECTIONS)
        self.sessions: set[PolicySession] = set()
        # Every session object still in memory, open or closed: a closed one that stays here leaks.
        self.session_objects: weakref.WeakSet[PolicySession] = weakref.WeakSet()
        self.scheduler: InferenceScheduler | None = None
        self.deploys = 0
        self.connections = 0
        torch.set_num_threads(config.torch_threads)
        if self.store is not None:
            removed = self.store.discard_staging()
            if removed:
                log.warning("discarded interrupted uploads in %s: %s", self.store.root / "staging", removed)
            self.active = self._start_from_store()
        else:
            try:
                self.active = prepare(path, config.inference_threads)
            except BundleError as exc:
                raise RuntimeStartError(str(exc)) from exc

    def _start_from_store(self) -> ActiveBundle:
        errors = []
        for candidate in (self.store.current, self.store.previous):
            if candidate is None:
                continue
            try:
                active = prepare(candidate, self.config.inference_threads)
            except BundleError as exc:
                errors.append(str(exc))
                log.error("cannot serve %s: %s", candidate, exc)
                continue
            if candidate != self.store.current:
                self.store.activate(candidate)
            return active
        raise RuntimeStartError(f"{self.store.root}: no servable bundle (current, previous): {errors or 'none'}")

    def get_active(self) -> ActiveBundle:
        with self._lock:
            return self.active

    def metadata(self) -> dict[str, Any]:
        bundle = self.get_active().bundle
        config = bundle.policy.config
        return {"server": "dexknot", "protocol": "openpi-websocket", "bundle_version": bundle.version,
                "method": bundle.runtime["method"], "obs_type": config.obs_type,
                "keypoint_validity": config.keypoint_validity, "action_dim": config.action_dim,
                "horizon": config.horizon, "n_action_steps": config.n_action_steps,
                "joint_names": bundle.runtime["joint_names"], "safety": bundle.runtime["safety"],
                "observation_keys": ["state", "episode_start", "rgb", "depth", "intrinsics", "depth_scale",
                                     "camera_to_base", "episode_seed"]}

    def health(self) -> dict[str, Any]:
        now = time.monotonic()
        sessions = list(self.sessions)
        return {"status": "ok", "bundle_version": self.get_active().version, "sessions": len(sessions),
                "max_sessions": self.config.max_sessions, "session_objects": len(self.session_objects),
                "holding": sum(session.watchdog_expired(now) for session in sessions), "deploys": self.deploys,
                "queued": self.scheduler.pending() if self.scheduler is not None else {},
                "resident_mb": resident_mb()}

    # deploy endpoint -------------------------------------------------------------------------------
    def authorised(self, header: str | None) -> bool:
        token = self.config.token
        if not token or not header or not header.startswith("Bearer "):
            return False
        return hmac.compare_digest(header[len("Bearer "):].encode(), token.encode())

    def deploy_upload(self, read_body: Any, length: int) -> dict[str, Any]:
        """Stage, verify, warm up and activate an uploaded tar; raises BundleError leaving the active bundle."""
        if self.store is None:
            raise BundleError("this runtime serves a plain bundle folder; start it on a target folder "
                              "(one with releases/ and current) to accept deploys")
        if length <= 0 or length > self.config.max_upload_bytes:
            raise BundleError(f"upload: Content-Length {length} outside 1..{self.config.max_upload_bytes}")
        staged = self.store.staging_dir()
        # Beside its own staging folder: ``with_suffix`` mapped every ``incoming.XXXX`` to one
        # ``incoming.tar`` that concurrent uploads overwrote.
        tar_path = staged.parent / f"{staged.name}.tar"
        try:
            with open(tar_path, "wb") as handle:
                remaining = length
                while remaining:
                    block = read_body(min(UPLOAD_CHUNK, remaining))
                    if not block:
                        raise BundleError(f"upload: connection closed with {remaining} bytes missing")
                    handle.write(block)
                    remaining -= len(block)
            safe_extract(tar_path, staged)
            tar_path.unlink()
            verify_bundle(staged)
            candidate = prepare(staged, self.config.inference_threads)
            with self._deploy_lock:  # one switch at a time: releases/, current, previous and pruning
                release = self.store.add(staged)
                candidate.bundle.path = release
                with self._lock:
                    previous = self.active
                    self.store.activate(release)
                    self.active = candidate
                    self.deploys += 1
                pruned = self.store.prune(self.config.keep_releases)
        finally:
            shutil.rmtree(staged, ignore_errors=True)
            tar_path.unlink(missing_ok=True)
        log.info("deployed %s (previous %s; pruned %s)", candidate.version, previous.version, pruned or "none")
        return {"active_version": candidate.version, "previous_version": previous.version}

    def reload(self) -> dict[str, Any]:
        """Serve the store's ``current`` (pushed there by a local or ssh target): verify, warm up, switch."""
        if self.store is None or self.store.current is None:
            raise BundleError("reload needs a target folder with a current release")
        current = self.store.current
        with self._lock:
            previous = self.active
        if current.name != previous.version:
            candidate = prepare(current, self.config.inference_threads)
            with self._lock:
                self.active = candidate
                self.deploys += 1
            log.info("reloaded %s (previous %s)", candidate.version, previous.version)
        return {"active_version": self.get_active().version, "previous_version": previous.version}

    def rollback(self) -> dict[str, Any]:
        if self.store is None:
            raise BundleError("rollback needs a target folder (releases/, current, previous)")
        target = self.store.previous
        if target is None:
            raise BundleError(f"{self.store.root}: no previous release")
        candidate = prepare(target, self.config.inference_threads)
        with self._deploy_lock, self._lock:
            previous = self.active
            self.store.rollback()
            self.active = candidate
        log.info("rolled back to %s (from %s)", candidate.version, previous.version)
        return {"active_version": candidate.version, "previous_version": previous.version}

    # websocket protocol ----------------------------------------------------------------------------
    def _decode(self, message: bytes) -> Any:
        return parse_observation(unpackb(message, self.config.max_message_bytes), N_JOINTS, True)

    async def handle(self, connection: ServerConnection, decoder: ThreadPoolExecutor) -> None:
        if len(self.sessions) >= self.config.max_sessions:
            # Two handshakes passed process_request's check at once: refuse the later one in words.
            await self._fail(connection, self._full_text(), BUSY_CLOSE_CODE)
            return
        self.connections += 1
        session = PolicySession(self.get_active, seed=self.config.seed + self.connections)
        self.sessions.add(session)
        self.session_objects.add(session)
        loop = asyncio.get_running_loop()
        try:
            await connection.send(packb(self.metadata()))
            async for message in connection:
                try:
                    if isinstance(message, str):
                        raise ProtocolError("expected a binary msgpack frame, got text")
                    received = session.clock()
                    obs = await loop.run_in_executor(decoder, self._decode, message)
                    del message
                    future = self.scheduler.submit(lambda obs=obs: session.step(obs, received),
                                                   session.needs_episode_start(obs))
                    reply = await asyncio.wrap_future(future)
                    del obs, future
                except ProtocolError as exc:
                    await self._fail(connection, f"observation rejected: {exc}")
                    return
                except Overloaded as exc:
                    await self._fail(connection, str(exc), BUSY_CLOSE_CODE)
                    return
                except Exception as exc:  # an unexpected failure ends this connection only
                    log.exception("inference failed")
                    await self._fail(connection, f"inference failed: {type(exc).__name__}: {exc}")
                    return
                await connection.send(packb(reply))
        except ConnectionClosed as exc:
            # websockets raises its one stored close exception: with this frame in its traceback it
            # would hold the session in a cycle with the connection until a full collection.
            exc.__traceback__ = None
        finally:
            self.sessions.discard(session)
            session.close()
            if not self.sessions:
                # Backstop for cycles through library objects (a connection and its stored
                # exception): with no robot connected a full collection costs nobody a reply.
                gc.collect()

    def _full_text(self) -> str:
        return (f"runtime full: {len(self.sessions)} of deploy.server.max_sessions = {self.config.max_sessions} "
                f"sessions open; retry later")

    @staticmethod
    async def _fail(connection: ServerConnection, text: str, code: int = ERROR_CLOSE_CODE) -> None:
        log.warning("%s: %s", connection.remote_address, text)
        try:
            await connection.send(text)
            await connection.close(code, "policy error" if code == ERROR_CLOSE_CODE else "try again later")
        except ConnectionClosed:
            pass

    def process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path == "/healthz":
            response = connection.respond(HTTPStatus.OK, json.dumps(self.health()) + "\n")
            response.headers["Content-Type"] = "application/json"
            return response
        if len(self.sessions) >= self.config.max_sessions:
            log.warning("%s: refused: %s", connection.remote_address, self._full_text())
            return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE, self._full_text() + "\n")
        return None

    async def serve(self, ready: threading.Event | None = None) -> None:
        cfg = self.config
        deploy_server = self._deploy_server()
        thread = threading.Thread(target=deploy_server.serve_forever, name="deploy-endpoint", daemon=True)
        thread.start()
        self.scheduler = InferenceScheduler(cfg.inference_threads, cfg.max_pending_starts)
        with ThreadPoolExecutor(DECODE_THREADS, thread_name_prefix="decode") as decoder:
            async with serve(lambda connection: self.handle(connection, decoder), cfg.host, cfg.port,
                             process_request=self.process_request, max_size=cfg.max_message_bytes,
                             compression=None) as server:
                log.info("serving %s on ws://%s:%d (deploy endpoint http://%s:%d)", self.active.version, cfg.host,
                         cfg.port, cfg.host, cfg.deploy_port)
                if ready is not None:
                    ready.set()
                try:
                    await server.serve_forever()
                finally:
                    deploy_server.shutdown()
                    self.scheduler.shutdown()

    def _deploy_server(self) -> ThreadingHTTPServer:
        runtime = self

        class DeployHandler(BaseHTTPRequestHandler):
            timeout = DEPLOY_SOCKET_TIMEOUT_S  # StreamRequestHandler sets it on the socket

            def handle(self) -> None:
                # Bounded threads: ThreadingHTTPServer starts one per connection, so refuse past the slots.
                if not runtime._deploy_slots.acquire(blocking=False):
                    self.close_connection = True
                    try:
                        self.raw_requestline = self.rfile.readline(65537)
                        if self.parse_request():
                            self._json(HTTPStatus.SERVICE_UNAVAILABLE,
                                       {"error": f"deploy endpoint busy ({DEPLOY_CONNECTIONS} connections)"})
                    except OSError:
                        pass
                    return
                try:
                    super().handle()
                except TimeoutError:
                    log.warning("deploy endpoint: %s timed out after %.0f s", self.client_address[0], self.timeout)
                finally:
                    runtime._deploy_slots.release()

            def handle_expect_100(self) -> bool:
                # ``Expect: 100-continue``: answer 401 before the client sends the body.
                if self.command == "PUT" and not runtime.authorised(self.headers.get("Authorization")):
                    self._refuse()
                    return False
                return super().handle_expect_100()

            def _refuse(self) -> None:
                log.warning("deploy endpoint: %s %s from %s refused: missing or wrong deploy token", self.command,
                            self.path, self.client_address[0])
                self._json(HTTPStatus.UNAUTHORIZED, {"error": "missing or wrong deploy token"})
                self.close_connection = True

            def _length(self) -> int | None:
                text = self.headers.get("Content-Length")
                try:
                    length = int(text or 0)
                except ValueError:
                    length = -1
                if length < 0:
                    self._json(HTTPStatus.BAD_REQUEST,
                               {"error": f"Content-Length {text!r}: expected a non-negative integer"})
                    self.close_connection = True
                    return None
                return length

            def _json(self, status: HTTPStatus, body: dict[str, Any]) -> None:
                data = (json.dumps(body) + "\n").encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def _drain(self, length: int) -> None:
                # After the answer: drop a bounded part of the refused body (see REFUSED_BODY_DRAIN).
                self.wfile.flush()
                length = min(length, REFUSED_BODY_DRAIN)
                deadline = time.monotonic() + REFUSED_DRAIN_S
                try:
                    while length and time.monotonic() < deadline:
                        self.connection.settimeout(max(0.01, deadline - time.monotonic()))
                        block = self.connection.recv(min(UPLOAD_CHUNK, length))
                        if not block:
                            break
                        length -= len(block)
                except OSError:
                    pass

            def _guarded(self, action: Any, length: int = 0) -> None:
                if not runtime.authorised(self.headers.get("Authorization")):
                    self._refuse()
                    self._drain(length)
                    return
                try:
                    self._json(HTTPStatus.OK, action())
                except BundleError as exc:
                    log.error("deploy refused: %s", exc)
                    self._json(HTTPStatus.UNPROCESSABLE_ENTITY,
                               {"error": str(exc), "active_version": runtime.get_active().version})
                except Exception as exc:  # anything else still gets an answer; the active bundle stays
                    log.exception("deploy failed")
                    self._json(HTTPStatus.INTERNAL_SERVER_ERROR,
                               {"error": f"{type(exc).__name__}: {exc}",
                                "active_version": runtime.get_active().version})
                    self.close_connection = True

            def do_GET(self) -> None:  # noqa: N802 (http.server naming)
                if self.path in ("/status", "/healthz"):
                    self._json(HTTPStatus.OK, runtime.health())
                else:
                    self._json(HTTPStatus.NOT_FOUND, {"error": f"no endpoint {self.path}"})

            def do_PUT(self) -> None:  # noqa: N802
                if self.path != "/deploy":
                    self._json(HTTPStatus.NOT_FOUND, {"error": f"no endpoint {self.path}"})
                    return
                length = self._length()
                if length is not None:
                    self._guarded(lambda: runtime.deploy_upload(self.rfile.read, length), length)

            def do_POST(self) -> None:  # noqa: N802
                actions = {"/rollback": runtime.rollback, "/reload": runtime.reload}
                if self.path not in actions:
                    self._json(HTTPStatus.NOT_FOUND, {"error": f"no endpoint {self.path}"})
                    return
                length = self._length()
                if length is not None:
                    self._guarded(actions[self.path], length)

            def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 (base-class signature)
                log.info("deploy endpoint: " + format, *args)

        server = ThreadingHTTPServer((self.config.host, self.config.deploy_port), DeployHandler)
        server.daemon_threads = True
        return server


def run_server(bundle_path: str | Path, config: ServerConfig) -> None:
    """Start the runtime and serve until interrupted."""
    runtime = Runtime(bundle_path, config)
    try:
        asyncio.run(runtime.serve())
    except KeyboardInterrupt:
        log.info("stopped")
