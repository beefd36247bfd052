"""The policy client: what a robot controller uses to ask a ``PolicyServer`` for action chunks.

    with PolicyClient("ws://127.0.0.1:8765") as policy:
        actions = policy.act(frames, instruction, state)  # uint8 [P, H, W, 3], str, float32 [d_s] -> float32 [T_A, d_A]

Synchronous (``websockets.sync``), one request in flight per client; needs only numpy,
msgpack and websockets, so it runs in a simulator's own environment.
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
    """The server answered a request with an error; ``server_message`` holds its text."""

    def __init__(self, server_message: str) -> None:
        super().__init__(f"policy server error: {server_message}")
        self.server_message = server_message


class PolicyClient:
    """A connection to a policy server. ``timeout`` (seconds, None: wait forever) bounds connecting and each reply.

    After a timeout or a lost connection the connection is dropped and the next request reconnects.
    """

    def __init__(self, url: str = DEFAULT_URL, timeout: float | None = 30.0) -> None:
        self.url = url
        self.timeout = timeout
        self._ws: ClientConnection | None = None
        self._stack = ExitStack()
        self._connect()

    def _connect(self) -> ClientConnection:
        if self._ws is None:
            # Entered as a context manager: the form every websockets version supports without a deprecation warning.
            self._ws = self._stack.enter_context(connect(self.url, open_timeout=self.timeout,
                                                         max_size=MAX_MESSAGE_BYTES, compression=None, **_NO_PROXY))
        return self._ws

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
        if isinstance(reply, str):
            raise PolicyError("the server sent a text frame instead of a msgpack message")
        out = unpack(reply)
        if not isinstance(out, dict):
            raise PolicyError(f"the server replied with {type(out).__name__} instead of a map")
        if "error" in out:
            raise PolicyError(str(out["error"]))
        return out

    def act(self, frames: np.ndarray, instruction: str, state: np.ndarray, seed: int | None = None) -> np.ndarray:
        """Ask for one action chunk: frames uint8 [P, H, W, 3], state float32 [d_s] -> actions float32 [T_A, d_A]."""
        frames = np.asarray(frames)
        if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
            raise ValueError(f"frames must be uint8 [P, H, W, 3], got {frames.dtype} {list(frames.shape)}")
        state = np.asarray(state, dtype=np.float32)
        if state.ndim != 1:
            raise ValueError(f"state must be a vector [d_s], got shape {list(state.shape)}")
        reply = self.request({"frames": frames, "instruction": str(instruction), "state": state,
                              "seed": None if seed is None else int(seed)})
        actions = reply.get("actions")
        if not isinstance(actions, np.ndarray) or actions.ndim != 2:
            raise PolicyError(f"the reply holds no actions array [T_A, d_A]: keys {sorted(reply)}")
        return actions.astype(np.float32, copy=False)

    def close(self) -> None:
        self._ws = None
        self._stack.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
