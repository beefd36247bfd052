"""The policy server, its client and wire format: real websocket connections on loopback.

openpi's protocol byte for byte and openpi-client itself: tests/test_openpi_protocol.py."""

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
from awam_dist.infer.wire import DTYPES, MAX_MESSAGE_BYTES, WireError, pack, unpack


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
            frames, instruction, state = request["frames"], request["prompt"], request["state"]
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
    return {"frames": np.full((2, 4, 4, 3), value, np.uint8), "prompt": instruction,
            "state": np.arange(5, dtype=np.float32) * value, "seed": seed}


def ndarray_map(dtype: object, shape: object, data: object, **extra: object) -> bytes:
    """An array in openpi's map encoding, with whatever (possibly lying) fields a client puts in it."""
    fields = {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}
    fields.update({k.encode(): v for k, v in extra.items()})
    return msgpack.packb({"x": fields}, use_bin_type=True)


def recv_metadata(ws) -> dict:
    """The metadata frame every connection gets first."""
    first = ws.recv(timeout=5)
    assert isinstance(first, bytes)
    return unpack(first)


def error_reply(ws) -> str:
    """The next reply, which must be an error: openpi's text frame."""
    reply = ws.recv(timeout=5)
    assert isinstance(reply, str) and reply, reply
    return reply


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
    assert [type(v) for v in out["numpy_scalars"]] == [np.float32, np.int64, np.bool_]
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
    (ndarray_map("<c8", [2], b"\x00" * 16), "not allowed"),
    (ndarray_map("|O", [1], b"\x00" * 8), "not allowed"),
    (ndarray_map("|V8", [1], b"\x00" * 8), "not allowed"),
    (ndarray_map("<U1", [1], b"\x00" * 4), "not allowed"),
    (ndarray_map("float32", [1], b"\x00" * 4), "not allowed"),  # names are not dtype.str
    (ndarray_map("<u2", [1], b"\x00" * 2), "not allowed"),
    (ndarray_map(b"<f4", [1], b"\x00" * 4), "not allowed"),
    (ndarray_map("<f4", [3], b"\x00" * 8), "needs 12 bytes"),  # a lying shape
    (ndarray_map("<f4", [2**31, 2**31], b"\x00" * 16), "needs 18446744073709551616 bytes"),
    (ndarray_map("|u1", [10**9, 10**9, 10**9], b""), "needs"),
    (ndarray_map("<f4", [-1], b""), "shape"),
    (ndarray_map("<f4", [True], b"\x00" * 4), "shape"),
    (ndarray_map("<f4", "3", b"\x00" * 12), "shape"),
    (ndarray_map("<f4", [1] * 33, b"\x00" * 4), "shape"),
    (ndarray_map("<f4", [3], "x" * 12), "not bytes"),
    (ndarray_map("<f4", [1], b"\x00" * 4, extra=1), "malformed array"),
    (msgpack.packb({"x": {b"__ndarray__": 1, b"data": b"", b"dtype": "<f4", b"shape": [0]}}), "malformed array"),
    (msgpack.packb({"x": {b"__ndarray__": True, b"data": b""}}), "malformed array"),
    (msgpack.packb({"x": {b"__npgeneric__": True, b"data": 1, b"dtype": "|O"}}), "not allowed"),
    (msgpack.packb({"x": {b"__npgeneric__": True, b"data": b"1", b"dtype": "<i8"}}), "not a number"),
    (msgpack.packb({"x": {b"__npgeneric__": True, b"data": 300, b"dtype": "|u1"}}), "does not fit"),
    (msgpack.packb(msgpack.ExtType(1, b"\x93")), "ext type 1"),
    (msgpack.packb(msgpack.ExtType(9, b"")), "ext type 9"),
    (msgpack.packb({"t": msgpack.Timestamp(1, 0)}), "Timestamp"),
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
        recv_metadata(ws)
        for payload in payloads:
            ws.send(payload)
            assert "not a valid msgpack message" in error_reply(ws)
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


def test_every_connection_gets_the_metadata_first_and_healthz_answers():
    metadata = {"frames_shape": [5, 64, 64, 3], "state_dim": 7, "action_shape": [12, 7], "control_hz": 20.0,
                "mean": np.zeros(3, np.float32)}
    with PolicyServer(EchoHandler(), metadata=metadata) as server:
        for _ in range(2):
            with connect(server.url) as ws:
                got = recv_metadata(ws)
                assert {k: v for k, v in got.items() if k != "mean"} == {k: v for k, v in metadata.items()
                                                                         if k != "mean"}
                np.testing.assert_array_equal(got["mean"], metadata["mean"])
        with PolicyClient(server.url, timeout=5) as client:
            assert client.metadata["action_shape"] == [12, 7]
            reply = client.request(request())
            assert set(reply) == {"actions", "echo", "seed", "server_timing"}
            assert reply["server_timing"]["infer_ms"] >= 0
        with socket.create_connection(("127.0.0.1", server.port), timeout=5) as s:
            s.sendall(b"GET /healthz HTTP/1.1\r\nHost: localhost\r\n\r\n")
            answer = s.recv(4096)
        assert answer.startswith(b"HTTP/1.1 200 OK") and answer.endswith(b"OK\n"), answer
    with pytest.raises(WireError, match="set"):
        PolicyServer(EchoHandler(), metadata={"bad": {1, 2}})  # refused at construction, not per connection


def test_the_client_refuses_a_server_that_sends_no_metadata():
    import asyncio

    from websockets.asyncio.server import serve

    async def silent(ws):
        await ws.wait_closed()

    async def text(ws):
        await ws.send("not ready")
        await ws.wait_closed()

    def run(handler, ready, stop, ports):
        async def main():
            async with serve(handler, "127.0.0.1", 0) as srv:
                ports.append(srv.sockets[0].getsockname()[1])
                ready.set()
                while not stop.is_set():
                    await asyncio.sleep(0.05)
        asyncio.run(main())

    for handler, error, match in ((silent, TimeoutError, "sent no metadata"), (text, PolicyError, "not ready")):
        ready, stop, ports = threading.Event(), threading.Event(), []
        thread = threading.Thread(target=run, args=(handler, ready, stop, ports))
        thread.start()
        try:
            assert ready.wait(10)
            with pytest.raises(error, match=match):
                PolicyClient(f"ws://127.0.0.1:{ports[0]}", timeout=0.5)
        finally:
            stop.set()
            thread.join(10)


def test_huge_frames_close_only_their_connection(server: PolicyServer):
    frames = np.zeros((MAX_MESSAGE_BYTES // (64 * 64 * 3) + 1, 64, 64, 3), np.uint8)  # just over the cap
    with pytest.raises(WireError, match="exceeds the limit"):
        pack({"frames": frames})
    raw = msgpack.packb({"frames": {b"__ndarray__": True, b"data": frames.tobytes(), b"dtype": "|u1",
                                    b"shape": list(frames.shape)}}, use_bin_type=True)
    with connect(server.url, max_size=None) as ws:
        recv_metadata(ws)
        ws.send(raw)
        with pytest.raises(ConnectionClosed) as info:
            ws.recv(timeout=10)
        assert info.value.rcvd.code == 1009  # websockets: message too big
    with PolicyClient(server.url, timeout=5) as client:
        assert client.request(request(7))["echo"] == "pick"


def test_a_flooding_client_does_not_starve_another(handler: EchoHandler):
    handler.delay = 0.02
    flood_size = 100
    with PolicyServer(handler) as server, connect(server.url) as flood, PolicyClient(server.url, timeout=10) as other:
        recv_metadata(flood)
        garbage = [b"\xc1", pickle.dumps([1]), ndarray_map("<f4", [10**6], b"")]
        sent = threading.Event()

        def send_all():
            for i in range(flood_size):
                flood.send(garbage[i % 3] if i % 2 else pack(request(1, f"flood {i}")))
            sent.set()

        sender = threading.Thread(target=send_all)
        sender.start()
        time.sleep(0.05)
        start = time.perf_counter()
        assert other.request(request(2, "polite"))["echo"] == "polite"
        waited = time.perf_counter() - start
        assert waited < flood_size * handler.delay / 2, f"waited {waited:.2f} s behind the flood"
        replies = [flood.recv(timeout=10) for _ in range(flood_size)]
        sender.join(10)
        assert sent.is_set()
    assert [isinstance(r, str) for r in replies] == [bool(i % 2) for i in range(flood_size)]
    assert [unpack(r)["echo"] for r in replies[::2]] == [f"flood {i}" for i in range(0, flood_size, 2)]
    assert handler.max_active == 1


def test_large_message(server: PolicyServer):
    # 1.5 MiB: over websockets' default limit of 1 MiB.
    frames = np.random.default_rng(0).integers(0, 256, (8, 256, 256, 3), dtype=np.uint8)
    with PolicyClient(server.url, timeout=10) as client:
        np.testing.assert_array_equal(client.act(frames, "x", np.zeros(3)), expected_actions(frames, np.zeros(3)))


def test_malformed_messages_get_error_replies_and_the_connection_keeps_serving(server: PolicyServer):
    bad = [b"\xc1", b"", "a text frame", pack([1, 2]), pack("string"), ndarray_map("<c8", [1], b"\x00" * 8),
           ndarray_map("<f4", [2], b"\x00"), ndarray_map("|O", [1], pickle.dumps(object()))]
    with connect(server.url) as ws:
        recv_metadata(ws)
        for message in bad:
            ws.send(message)
            assert error_reply(ws).startswith("WireError: "), message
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
                    assert reply["echo"] == req["prompt"] and reply["seed"] == value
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
    alias = {"frames": req["frames"], "state": req["state"], "instruction": "open", "seed": np.int64(5)}
    handle(alias)
    assert policy.calls[-1][1] == "open" and policy.calls[-1][3] == 5 and type(policy.calls[-1][3]) is int
    with pytest.raises(ValueError, match=r"missing \['state'\].*frames, state, prompt \(or instruction\)"):
        handle({"frames": req["frames"], "prompt": "x"})
    with pytest.raises(ValueError, match=r"missing \['prompt'\]"):
        handle({"frames": req["frames"], "state": req["state"]})
    with pytest.raises(ValueError, match=r"unknown \['temperature'\]"):
        handle({**req, "temperature": 1.0})
    with pytest.raises(ValueError, match="not both"):
        handle({**req, "instruction": "y"})
    for seed in (1.5, True, "3", [1]):
        with pytest.raises(ValueError, match="seed must be an integer"):
            handle({**req, "seed": seed})
    assert len(policy.calls) == 3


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

from awam_dist.infer.sampler import SamplerConfig

class Policy:
    sampler = SamplerConfig()

    def act(self, frames, instruction, state, seed=None):
        return np.full((4, 2), len(instruction), np.float32)

    def metadata(self):
        return {"frames_shape": [1, 2, 2, 3], "world_steps": self.sampler.world_steps}

def load_policy(checkpoint, encoders=None, device="cpu", stats=None, dataset=None):
    assert (checkpoint, encoders, device, stats, dataset) == ("ckpt", "enc", "cpu", "stats.json", "mw")
    return Policy()

sys.modules["awam_dist.infer.policy"] = types.SimpleNamespace(load_policy=load_policy)
sys.argv = ["serve_policy.py", "--checkpoint", "ckpt", "--encoders", "enc", "--stats", "stats.json", "--port", "0",
            "--dataset", "mw", "--world-steps", "3"]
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
            # the policy's metadata, after --world-steps replaced the sampler default
            assert client.metadata == {"frames_shape": [1, 2, 2, 3], "world_steps": 3}
        assert actions.shape == (4, 2) and (actions == 3).all()
        proc.send_signal(stop_signal)
        assert proc.wait(10) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()
