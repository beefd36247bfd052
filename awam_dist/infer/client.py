"""The policy client: what a robot controller uses to ask a policy server for action chunks.

    with PolicyClient("ws://127.0.0.1:8765") as policy:
        print(policy.metadata["frames_shape"])            # what the server expects, sent on connect
        actions = policy.act(frames, instruction, state)  # uint8 [P, H, W, 3], str, float32 [d_s] -> float32 [T_A, d_A]

It speaks openpi's websocket protocol (``awam_dist.infer.server``), so it also talks to openpi
servers, and it is an openpi ``BasePolicy`` by duck typing (``infer(obs) -> dict``, ``reset()``):
``openpi_client.action_chunk_broker.ActionChunkBroker(PolicyClient(url), action_horizon=4)``
executes the first 4 actions of each chunk, one per ``infer``, before asking again.

Synchronous (``websockets.sync``), one request in flight per client; needs only numpy,
msgpack and websockets (no torch), so it runs in a simulator's own environment.
"""

from __future__ import annotations

import inspect
from contextlib import ExitStack
from typing import Any, Self

import numpy as np
from websockets.sync.client import ClientConnection, connect

from awam_dist.infer.wire import MAX_MESSAGE_BYTES, pack, unpack

DEFAULT_URL = "ws://127.0.0.1:8765"
# websockets >= 15 routes connections through the environment's HTTP proxy unless told not to.
_NO_PROXY: dict[str, Any] = {"proxy": None} if "proxy" in inspect.signature(connect).parameters else {}


class PolicyError(RuntimeError):
    """The server answered with an error (a text frame) or not in the protocol; ``server_message`` holds its text."""

    def __init__(self, server_message: str) -> None:
        super().__init__(f"policy server error: {server_message}")
        self.server_message = server_message


class PolicyClient:
    """A connection to a policy server. ``timeout`` (seconds, None: wait forever) bounds connecting and each reply.

    ``metadata`` is the map the server sent on connect. After a timeout or a lost connection the
    connection is dropped and the next request reconnects (and reads the metadata again).
    """

    def __init__(self, url: str = DEFAULT_URL, timeout: float | None = 30.0) -> None:
        self.url = url
        self.timeout = timeout
        self.metadata: dict = {}
        self._ws: ClientConnection | None = None
        self._stack = ExitStack()
        self._connect()

    def _connect(self) -> ClientConnection:
        if self._ws is None:
            # Entered as a context manager: the form every websockets version supports without a deprecation warning.
            ws = self._stack.enter_context(connect(self.url, open_timeout=self.timeout, max_size=MAX_MESSAGE_BYTES,
                                                   compression=None, **_NO_PROXY))
            try:
                self.metadata = self._decode(ws.recv(timeout=self.timeout), "metadata")
            except TimeoutError:
                self.close()
                raise TimeoutError(f"{self.url} sent no metadata within {self.timeout} s (not a policy server?)") \
                    from None
            except BaseException:
                self.close()
                raise
            self._ws = ws
        return self._ws

    @staticmethod
    def _decode(frame: bytes | str, what: str) -> dict:
        if isinstance(frame, str):
            raise PolicyError(frame)
        out = unpack(frame)
        if not isinstance(out, dict):
            raise PolicyError(f"the server sent {type(out).__name__} as its {what} instead of a map")
        return out

    def request(self, message: dict) -> dict:
        """Send one request and wait for its reply; raises ``PolicyError`` when the reply is an error."""
        data = pack(message)
        ws = self._connect()
        try:
            ws.send(data)
            reply = ws.recv(timeout=self.timeout)
        except TimeoutError:
            # A late reply would be taken for the next request's: start over on a fresh connection.
            self.close()
            raise TimeoutError(f"no reply from {self.url} within {self.timeout} s") from None
        except Exception:
            self.close()
            raise
        return self._decode(reply, "reply")

    def act(self, frames: np.ndarray, instruction: str, state: np.ndarray, seed: int | None = None) -> np.ndarray:
        """Ask for one action chunk: frames uint8 [P, H, W, 3], state float32 [d_s] -> actions float32 [T_A, d_A]."""
        frames = np.asarray(frames)
        if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
            raise ValueError(f"frames must be uint8 [P, H, W, 3], got {frames.dtype} {list(frames.shape)}")
        state = np.asarray(state, dtype=np.float32)
        if state.ndim != 1:
            raise ValueError(f"state must be a vector [d_s], got shape {list(state.shape)}")
        message = {"frames": frames, "state": state, "prompt": str(instruction)}
        if seed is not None:
            message["seed"] = int(seed)
        reply = self.request(message)
        actions = reply.get("actions")
        if not isinstance(actions, np.ndarray) or actions.ndim != 2:
            raise PolicyError(f"the reply holds no actions array [T_A, d_A]: keys {sorted(reply)}")
        return actions.astype(np.float32, copy=False)

    # openpi's BasePolicy interface

    def infer(self, obs: dict) -> dict:
        """One observation map -> the reply map (openpi's ``BasePolicy.infer``)."""
        return self.request(obs)

    def reset(self) -> None:
        """Nothing to reset: the server keeps no state between requests."""

    def close(self) -> None:
        self._ws = None
        self._stack.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
