"""The policy server, its client and wire format: real websocket connections on loopback."""

from __future__ import annotations

import builtins
import logging
import pickle
import re
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from awam_dist.infer.client import PolicyClient, PolicyError
from awam_dist.infer.server import PolicyServer, policy_handler
from awam_dist.infer.wire import ARRAY_EXT, DTYPES, MAX_MESSAGE_BYTES, WireError, pack, unpack


class EchoHandler:
    """A deterministic handler that records how many requests ran at once (no lock: the server must serialise)."""

    def __init__(self, delay: float = 0.0) -> None:
        self.delay = delay
        self.active = 0
        self.max_active = 0
        self.calls = 0

    def __call__(self, request: dict) -> dict:
        self.active += 1
        self.max_active = max(self.max_active, self.active)
        try:
            self.calls += 1
            time.sleep(self.delay)
            frames, instruction, state = request["frames"], request["instruction"], request["state"]
            if instruction == "crash":
                raise RuntimeError("boom")
            if instruction.startswith("sleep"):
                time.sleep(float(instruction.split()[1]))
            if frames.dtype != np.uint8:
                raise ValueError(f"frames must be uint8, got {frames.dtype}")
            actions = np.full((12, 7), frames.mean() + state.sum(), np.float32)
            return {"actions": actions, "echo": instruction, "seed": request.get("seed")}
        finally:
            self.active -= 1


def expected_actions(frames: np.ndarray, state: np.ndarray) -> np.ndarray:
    return np.full((12, 7), frames.mean() + state.sum(), np.float32)


def request(value: int = 3, instruction: str = "pick", seed: int | None = 0) -> dict:
    return {"frames": np.full((2, 4, 4, 3), value, np.uint8), "instruction": instruction,
            "state": np.arange(5, dtype=np.float32) * value, "seed": seed}


def array_ext(name: object, shape: object, data: object) -> bytes:
    return msgpack.packb(msgpack.ExtType(ARRAY_EXT, msgpack.packb([name, shape, data], use_bin_type=True)))


class WriteMarker:
    """Unpickling this opens (so creates) the marker file: the payload a pickle-based server would run."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):
        return builtins.open, (str(self.path), "w")


@pytest.fixture
def handler() -> EchoHandler:
    return EchoHandler()


@pytest.fixture
def server(handler: EchoHandler):
    with PolicyServer(handler) as srv:
        yield srv


# The wire format


def test_wire_round_trip_is_bit_exact():
    rng = np.random.default_rng(0)
    # Random bit patterns: NaN payloads, subnormals and -0.0 must survive for the floats.
    arrays = {name: rng.integers(0, 256, 60 * dtype.itemsize, dtype=np.uint8).view(dtype).reshape(3, 4, 5)
              for name, dtype in DTYPES.items() if name != "bool"}
    arrays["bool"] = rng.integers(0, 2, (3, 4, 5)).astype(bool)
    message = {
        "arrays": arrays,
        "nested": [{"a": arrays["float32"][1], "b": [arrays["int64"], (1, 2.5, None)]}, "text", b"\x00bytes"],
        "scalar0d": np.array(7, np.int32),
        "empty": np.zeros((0, 3), np.float16),
        "strided": arrays["float64"][:, ::2].T,
        "big_endian": np.arange(6, dtype=">i4").reshape(2, 3),
        "numpy_scalars": [np.float32(1.5), np.int64(-3), np.bool_(True)],
        "plain": {"int": -(2**40), "float": 0.1, "bool": False, "none": None},
    }
    out = unpack(pack(message))

    def same(a: np.ndarray, b: np.ndarray) -> None:
        assert isinstance(b, np.ndarray) and b.dtype == a.dtype.newbyteorder("=") and b.shape == a.shape
        assert np.ascontiguousarray(a, dtype=b.dtype).tobytes() == b.tobytes()
        assert b.flags.writeable and b.flags.c_contiguous

    for name in DTYPES:
        same(arrays[name], out["arrays"][name])
    same(arrays["float32"][1], out["nested"][0]["a"])
    same(arrays["int64"], out["nested"][0]["b"][0])
    assert out["nested"][0]["b"][1] == [1, 2.5, None]
    assert out["nested"][1:] == ["text", b"\x00bytes"]
    for key in ("scalar0d", "empty", "strided", "big_endian"):
        same(message[key], out[key])
    assert out["big_endian"].tolist() == [[0, 1, 2], [3, 4, 5]]
    assert out["numpy_scalars"] == [1.5, -3, True]
    assert out["plain"] == message["plain"]


@pytest.mark.parametrize("array", [np.zeros(3, np.complex64), np.array([object()], dtype=object),
                                   np.zeros(2, np.uint16), np.array(["a"])])
def test_pack_refuses_disallowed_dtypes(array: np.ndarray):
    with pytest.raises(WireError, match="dtype"):
        pack({"x": array})


def test_pack_refuses_unknown_objects():
    with pytest.raises(WireError, match="set"):
        pack({"x": {1, 2}})


@pytest.mark.parametrize("data, match", [
    (array_ext("complex64", [2], b"\x00" * 16), "not allowed"),
    (array_ext("object", [1], b"\x00" * 8), "not allowed"),
    (array_ext("<f4", [1], b"\x00" * 4), "not allowed"),
    (array_ext("float32", [3], b"\x00" * 8), "needs 12 bytes"),
    (array_ext("float32", [-1], b""), "shape"),
    (array_ext("float32", [True], b"\x00" * 4), "shape"),
    (array_ext("float32", "3", b"\x00" * 12), "shape"),
    (array_ext("float32", [3], "x" * 12), "not bytes"),
    (msgpack.packb(msgpack.ExtType(ARRAY_EXT, b"\xc1")), "malformed"),
    (msgpack.packb(msgpack.ExtType(9, b"")), "ext type 9"),
    (msgpack.packb({1: 2}), "map key"),
    (b"\xc1", "not a valid msgpack"),
    (b"\x92\x01", "not a valid msgpack"),
    (pickle.dumps({"a": 1}), "not a valid msgpack"),
    (b"\x90" * (MAX_MESSAGE_BYTES + 1), "exceeds the limit"),
])
def test_unpack_refuses_bad_messages(data: bytes, match: str):
    with pytest.raises(WireError, match=match):
        unpack(data)
    assert issubclass(WireError, ValueError)


def test_pickle_payload_is_never_run(tmp_path: Path, server: PolicyServer):
    live = tmp_path / "control"
    pickle.loads(pickle.dumps(WriteMarker(live))).close()
    assert live.exists(), "the payload must be live for this test to mean anything"
    marker = tmp_path / "marker"
    payloads = [pickle.dumps(WriteMarker(marker), protocol=p) for p in range(pickle.HIGHEST_PROTOCOL + 1)]
    for payload in payloads:
        with pytest.raises(WireError):
            unpack(payload)
    with connect(server.url) as ws:
        for payload in payloads:
            ws.send(payload)
            assert "error" in unpack(ws.recv(timeout=5))
    assert not marker.exists()


# The server


def test_valid_request_gets_its_reply(server: PolicyServer, handler: EchoHandler):
    assert server.port > 0 and server.url == f"ws://127.0.0.1:{server.port}"
    with PolicyClient(server.url, timeout=5) as client:
        req = request(5, "open the drawer", seed=11)
        reply = client.request(req)
        assert reply["echo"] == "open the drawer" and reply["seed"] == 11
        np.testing.assert_array_equal(reply["actions"], expected_actions(req["frames"], req["state"]))
        actions = client.act(req["frames"], "open the drawer", req["state"].astype(np.float64))
        assert actions.dtype == np.float32 and actions.shape == (12, 7)
        np.testing.assert_array_equal(actions, expected_actions(req["frames"], req["state"]))
    assert handler.calls == 2


def test_large_message(server: PolicyServer):
    # 1.5 MiB: over websockets' default limit of 1 MiB.
    frames = np.random.default_rng(0).integers(0, 256, (8, 256, 256, 3), dtype=np.uint8)
    with PolicyClient(server.url, timeout=10) as client:
        np.testing.assert_array_equal(client.act(frames, "x", np.zeros(3)), expected_actions(frames, np.zeros(3)))


def test_malformed_messages_get_error_replies_and_the_connection_keeps_serving(server: PolicyServer):
    bad = [b"\xc1", b"", "a text frame", pack([1, 2]), pack("string"), array_ext("complex64", [1], b"\x00" * 8),
           array_ext("float32", [2], b"\x00")]
    with connect(server.url) as ws:
        for message in bad:
            ws.send(message)
            reply = unpack(ws.recv(timeout=5))
            assert set(reply) == {"error"} and isinstance(reply["error"], str) and reply["error"], message
            ws.send(pack(request(2)))
            reply = unpack(ws.recv(timeout=5))
            assert reply["echo"] == "pick"


def test_handler_errors_are_replied(server: PolicyServer, caplog: pytest.LogCaptureFixture):
    with PolicyClient(server.url, timeout=5) as client:
        wrong = request()
        wrong["frames"] = wrong["frames"].astype(np.float32)
        with pytest.raises(PolicyError, match="ValueError: frames must be uint8") as info:
            client.request(wrong)
        assert info.value.server_message == "ValueError: frames must be uint8, got float32"
        with pytest.raises(PolicyError, match="KeyError"):
            client.request({"frames": request()["frames"]})
        with caplog.at_level(logging.WARNING, logger="awam_dist.infer.server"), \
                pytest.raises(PolicyError, match="RuntimeError: boom"):
            client.request(request(instruction="crash"))
        assert any(r.exc_info and "boom" in str(r.exc_info[1]) for r in caplog.records)
        assert client.request(request(1))["echo"] == "pick"
    with PolicyClient(server.url, timeout=5) as client:
        assert client.request(request(1))["echo"] == "pick"


def test_concurrent_clients_get_their_own_replies_one_at_a_time():
    handler = EchoHandler(delay=0.002)
    n_clients, n_requests = 4, 10
    barrier = threading.Barrier(n_clients)
    failures: list[Exception] = []
    counts = [0] * n_clients

    def drive(c: int) -> None:
        try:
            with PolicyClient(server.url, timeout=10) as client:
                barrier.wait()
                for i in range(n_requests):
                    value = 10 * c + i
                    req = request(value, f"client {c} request {i}", seed=value)
                    reply = client.request(req)
                    assert reply["echo"] == req["instruction"] and reply["seed"] == value
                    np.testing.assert_array_equal(reply["actions"], expected_actions(req["frames"], req["state"]))
                    counts[c] += 1
        except Exception as e:
            failures.append(e)

    with PolicyServer(handler) as server:
        threads = [threading.Thread(target=drive, args=(c,)) for c in range(n_clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
    assert not failures, failures
    assert counts == [n_requests] * n_clients
    assert handler.calls == n_clients * n_requests
    assert handler.max_active == 1


def test_timeout_drops_the_connection_and_the_client_reconnects(server: PolicyServer):
    with PolicyClient(server.url, timeout=0.1) as client:
        with pytest.raises(TimeoutError):
            client.request(request(instruction="sleep 0.4"))
        client.timeout = 5
        reply = client.request(request(4))  # a fresh connection: not the late reply of the slow request
        assert reply["echo"] == "pick"
        np.testing.assert_array_equal(reply["actions"], expected_actions(request(4)["frames"], request(4)["state"]))


def test_client_checks_inputs(server: PolicyServer):
    with PolicyClient(server.url, timeout=5) as client:
        with pytest.raises(ValueError, match="uint8"):
            client.act(np.zeros((2, 4, 4, 3), np.float32), "x", np.zeros(3))
        with pytest.raises(ValueError, match="vector"):
            client.act(np.zeros((2, 4, 4, 3), np.uint8), "x", np.zeros((1, 3)))


def test_stop_frees_the_port(handler: EchoHandler):
    server = PolicyServer(handler).start()
    port = server.port
    client = PolicyClient(server.url, timeout=5)
    assert client.request(request())["echo"] == "pick"
    server.stop()
    with pytest.raises((ConnectionClosed, OSError)):
        client.request(request())
    with pytest.raises(OSError):
        PolicyClient(f"ws://127.0.0.1:{port}", timeout=2)
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as asyncio does: the port is free, not lingering
        s.bind(("127.0.0.1", port))
    with PolicyServer(handler, port=port) as again, PolicyClient(again.url, timeout=5) as client:
        assert again.port == port and client.request(request())["echo"] == "pick"
    server.stop()  # a second stop is a no-op


def test_start_fails_on_a_busy_port(server: PolicyServer, handler: EchoHandler):
    with pytest.raises(OSError):
        PolicyServer(handler, port=server.port).start()


# policy_handler


class FakePolicy:
    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def act(self, frames: np.ndarray, instruction: str, state: np.ndarray, seed: int | None = None) -> np.ndarray:
        self.calls.append((frames, instruction, state, seed))
        if frames.ndim != 4:
            raise ValueError("frames must be [P, H, W, 3]")
        return np.full((6, 4), seed or 0, np.float32)


def test_policy_handler_keys():
    policy = FakePolicy()
    handle = policy_handler(policy)
    req = request(seed=3)
    assert handle(req)["actions"].shape == (6, 4)
    assert policy.calls[-1][1:] == ("pick", req["state"], 3)
    del req["seed"]
    handle(req)
    assert policy.calls[-1][3] is None
    with pytest.raises(ValueError, match=r"missing \['state'\].*frames, instruction, state and optionally seed"):
        handle({"frames": req["frames"], "instruction": "x"})
    with pytest.raises(ValueError, match=r"unknown \['temperature'\]"):
        handle({**req, "temperature": 1.0})
    assert len(policy.calls) == 2


def test_policy_handler_through_the_server():
    policy = FakePolicy()
    with PolicyServer(policy_handler(policy)) as server, PolicyClient(server.url, timeout=5) as client:
        actions = client.act(np.zeros((2, 4, 4, 3), np.uint8), "close the door", np.zeros(3), seed=np.int64(2))
        assert actions.dtype == np.float32 and actions.shape == (6, 4) and (actions == 2).all()
        with pytest.raises(PolicyError, match="unknown"):
            client.request({**request(), "extra": 1})
        with pytest.raises(PolicyError, match="ValueError: frames must be"):
            client.request({**request(), "frames": np.zeros((4, 4, 3), np.uint8)})
        assert client.act(np.zeros((1, 2, 2, 3), np.uint8), "y", np.zeros(2)).shape == (6, 4)


STUB_CLI = """
import runpy, signal, sys, types
import numpy as np

# A background job inherits SIGINT ignored; a terminal's Ctrl-C is what this test means.
signal.signal(signal.SIGINT, signal.default_int_handler)

class Policy:
    def act(self, frames, instruction, state, seed=None):
        return np.full((4, 2), len(instruction), np.float32)

def load_policy(checkpoint, encoders=None, device="cpu", stats=None):
    assert (checkpoint, encoders, device, stats) == ("ckpt", "enc", "cpu", "stats.json")
    return Policy()

sys.modules["awam_dist.infer.policy"] = types.SimpleNamespace(load_policy=load_policy)
sys.argv = ["serve_policy.py", "--checkpoint", "ckpt", "--encoders", "enc", "--stats", "stats.json", "--port", "0"]
runpy.run_path(%r, run_name="__main__")
"""


@pytest.mark.parametrize("stop_signal", [signal.SIGINT, signal.SIGTERM])
def test_serve_policy_cli_serves_and_stops_cleanly(stop_signal: int):
    script = Path(__file__).resolve().parents[1] / "tools" / "serve_policy.py"
    proc = subprocess.Popen([sys.executable, "-c", STUB_CLI % str(script)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert select.select([proc.stdout], [], [], 30)[0], "the server printed no URL within 30 s"
        line = proc.stdout.readline()
        url = re.search(r"ws://127\.0\.0\.1:\d+", line)
        assert url, line + proc.stderr.read() if proc.poll() is not None else line
        with PolicyClient(url.group(0), timeout=5) as client:
            actions = client.act(np.zeros((1, 2, 2, 3), np.uint8), "abc", np.zeros(2))
        assert actions.shape == (4, 2) and (actions == 3).all()
        proc.send_signal(stop_signal)
        assert proc.wait(10) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()
