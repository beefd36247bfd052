"""The policy server: openpi's websocket protocol in front of a synchronous handler.

The protocol is the one openpi's ``WebsocketPolicyServer`` speaks and openpi-client's
``WebsocketClientPolicy`` expects, so robot harnesses written for openpi connect unmodified:

1. on connect the server sends one binary frame: the metadata map describing the policy;
2. each binary frame from the client is one observation map (encoding: ``awam_dist.infer.wire``),
   answered by one binary frame, the reply map, which also holds ``server_timing: {infer_ms}``;
3. a request that cannot be answered gets a **text** frame with the error message (openpi's
   client raises it as ``RuntimeError``). Unlike openpi's server, which sends a traceback and
   closes the connection, this one sends ``"ErrorType: message"`` and keeps the connection open;
4. ``GET /healthz`` on the same port answers ``200 OK`` (load balancers, readiness probes).

The handler (a PyTorch policy, not thread-safe) runs in one worker thread, so the requests of
all connections are served one at a time, in arrival order, while the event loop keeps
accepting connections and answering pings. A connection submits its next request only after
its reply is sent, so a client flooding the server gets one turn per round like any other.
Memory is bounded per connection by ``max_size`` (a larger frame closes that connection with
websockets' "message too big" close code 1009) times ``MAX_QUEUE`` frames read ahead.

The endpoint is unauthenticated and unencrypted: it binds to loopback by default; binding to
another host (``0.0.0.0``, a LAN address) lets anyone who can reach that port drive the policy.
"""

from __future__ import annotations

import asyncio
import http
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Protocol, Self

import numpy as np
from websockets.asyncio.server import Request, Response, Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from awam_dist.infer.wire import MAX_MESSAGE_BYTES, WireError, pack, unpack

log = logging.getLogger(__name__)

Handler = Callable[[dict], dict]
# Errors that mean "bad request": answered without a traceback in the log.
REQUEST_ERRORS = (WireError, ValueError, KeyError, TypeError)
MAX_QUEUE = 4  # frames websockets reads ahead per connection
HEALTH_PATH = "/healthz"
REQUEST_KEYS = ("frames", "state", "prompt", "instruction", "seed")


class Policy(Protocol):
    def act(self, frames: np.ndarray, instruction: str, state: np.ndarray, seed: int | None = None) -> np.ndarray: ...


def policy_handler(policy: Policy) -> Handler:
    """The handler serving ``policy``: ``{frames, state, prompt[, seed]}`` -> ``{"actions": [T_A, d_A]}``.

    ``instruction`` is accepted as another name of ``prompt`` (openpi's key); unknown keys are
    refused, so that a harness sending ``observation/image`` learns it at once instead of acting on
    defaults.
    """
    valid = "frames, state, prompt (or instruction) and optionally seed"

    def handle(request: dict) -> dict:
        unknown = sorted(str(k) for k in request if k not in REQUEST_KEYS)
        if "prompt" in request and "instruction" in request:
            raise ValueError("a request names its instruction once: prompt or instruction, not both")
        missing = [k for k in ("frames", "state") if k not in request]
        if "prompt" not in request and "instruction" not in request:
            missing.append("prompt")
        if missing or unknown:
            problems = ([f"missing {missing}"] if missing else []) + ([f"unknown {unknown}"] if unknown else [])
            raise ValueError(f"bad request keys ({'; '.join(problems)}); a request holds {valid}")
        seed = request.get("seed")
        if seed is not None and (isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer))):
            raise ValueError(f"seed must be an integer or nil, got {type(seed).__name__}")
        instruction = request["prompt"] if "prompt" in request else request["instruction"]
        actions = policy.act(request["frames"], instruction, request["state"], None if seed is None else int(seed))
        return {"actions": actions}

    return handle


def _error_text(e: BaseException) -> str:
    return f"{type(e).__name__}: {e}"


def _health_check(connection: ServerConnection, request: Request) -> Response | None:
    if request.path == HEALTH_PATH:
        return connection.respond(http.HTTPStatus.OK, "OK\n")
    return None  # go on with the websocket handshake


class PolicyServer:
    """Serve ``handler`` over websockets on ``ws://host:port`` (``port=0``: a free port, see ``port`` after ``start``).

    ``metadata`` (plain values and arrays) is the map every connection receives first. Bound to
    loopback by default; any other host exposes an unauthenticated endpoint.
    """

    def __init__(self, handler: Handler, host: str = "127.0.0.1", port: int = 0,
                 max_size: int = MAX_MESSAGE_BYTES, metadata: dict[str, Any] | None = None) -> None:
        self.handler = handler
        self.host = host
        self.port = port
        self.max_size = max_size
        self.metadata = dict(metadata or {})
        self._metadata_frame = pack(self.metadata)  # fails here, not on the first connection
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stopping: asyncio.Event | None = None
        self._executor: ThreadPoolExecutor | None = None
        self._requests = 0

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    # Request handling (worker thread)

    def _answer(self, data: bytes | str, peer: str) -> bytes | str:
        """The reply frame: msgpack bytes, or the error text; never raises."""
        start = time.perf_counter()
        self._requests += 1
        number = self._requests
        try:
            if isinstance(data, str):
                raise WireError("expected a binary msgpack message, got a text frame")
            request = unpack(data)
            if not isinstance(request, dict):
                raise WireError(f"a request must be a msgpack map, got {type(request).__name__}")
            reply = self.handler(request)
            if not isinstance(reply, dict):
                raise TypeError(f"handler returned {type(reply).__name__}, expected dict")
            timing = {"infer_ms": 1e3 * (time.perf_counter() - start)}
            out = pack({**reply, "server_timing": reply.get("server_timing", timing)})
        except REQUEST_ERRORS as e:
            log.warning("request %d from %s refused: %s", number, peer, _error_text(e))
            return _error_text(e)
        except Exception as e:
            log.exception("request %d from %s failed in the handler", number, peer)
            return _error_text(e)
        log.debug("request %d from %s: %d bytes in, %d bytes out, %.1f ms",
                  number, peer, len(data), len(out), 1e3 * (time.perf_counter() - start))
        return out

    # Event loop (server thread)

    async def _connection(self, ws: ServerConnection) -> None:
        peer = "{}:{}".format(*ws.remote_address[:2]) if ws.remote_address else "?"
        log.debug("connection from %s", peer)
        loop = asyncio.get_running_loop()
        try:
            await ws.send(self._metadata_frame)
            async for message in ws:
                reply = await loop.run_in_executor(self._executor, self._answer, message, peer)
                await ws.send(reply)
        except ConnectionClosed:
            pass
        log.debug("connection from %s closed", peer)

    async def _main(self, ready: threading.Event, failure: list[Exception]) -> None:
        self._loop = asyncio.get_running_loop()
        self._stopping = asyncio.Event()
        try:
            server: Server = await serve(self._connection, self.host, self.port, max_size=self.max_size,
                                         max_queue=MAX_QUEUE, compression=None, process_request=_health_check)
        except Exception as e:
            failure.append(e)
            ready.set()
            return
        self.port = server.sockets[0].getsockname()[1]
        ready.set()
        try:
            await self._stopping.wait()
        finally:
            server.close()
            await server.wait_closed()

    def start(self) -> Self:
        """Start serving in a background thread; returns once listening (``port`` then holds the real port)."""
        if self._thread is not None:
            raise RuntimeError("the server is already running")
        ready = threading.Event()
        failure: list[Exception] = []
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy-handler")
        self._thread = threading.Thread(target=asyncio.run, args=(self._main(ready, failure),), name="policy-server",
                                        daemon=True)
        self._thread.start()
        while not ready.wait(0.1):
            if not self._thread.is_alive():
                self._thread = None
                self._executor.shutdown(wait=False)
                raise RuntimeError("the policy server thread died before listening")
        if failure:
            self._thread.join()
            self._thread = None
            self._executor.shutdown(wait=False)
            raise failure[0]
        log.info("policy server listening on %s", self.url)
        return self

    def stop(self, timeout: float = 10.0) -> None:
        """Close every connection and the listening socket; waits for a running request to finish."""
        thread, self._thread = self._thread, None
        if thread is None:
            return
        if thread.is_alive():
            self._loop.call_soon_threadsafe(self._stopping.set)
        thread.join(timeout)
        if thread.is_alive():  # a handler call still running: leave it behind rather than hang
            log.warning("policy server on %s: a request is still running after %.0f s; not waiting", self.url, timeout)
        self._executor.shutdown(wait=not thread.is_alive(), cancel_futures=True)
        log.info("policy server on %s stopped", self.url)

    def serve_forever(self) -> None:
        """Serve until Ctrl-C (or ``stop`` from another thread); starts the server if needed."""
        if self._thread is None:
            self.start()
        thread = self._thread
        try:
            while thread.is_alive():
                thread.join(0.5)
        except KeyboardInterrupt:
            log.info("interrupted")
        finally:
            self.stop()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
