"""openpi's wire protocol: the exact bytes of openpi-client 0.1.2's msgpack-numpy, written out by hand here, and
(slow) openpi-client itself, installed in a virtual environment of its own, driving the server.

The expected encodings follow openpi_client/msgpack_numpy.py: an array is a msgpack map with the
bin keys __ndarray__, data, dtype, shape in that order (dtype as numpy's dtype.str, shape an
array), a numpy scalar a map with __npgeneric__, data, dtype, and a float64 scalar a plain float.
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from websockets.sync.client import connect

from awam_dist.infer.server import PolicyServer, policy_handler
from awam_dist.infer.wire import pack, unpack

REPO = Path(__file__).resolve().parents[1]
OPENPI_CLIENT = "openpi-client==0.1.2"


def bin8(data: bytes) -> bytes:
    return b"\xc4" + bytes([len(data)]) + data


def fixstr(text: str) -> bytes:
    return bytes([0xA0 | len(text)]) + text.encode()


def openpi_array(dtype: str, shape: list[int], data: bytes) -> bytes:
    """openpi's encoding of one array (data shorter than 256 bytes, at most 15 dims of small sizes)."""
    return (b"\x84" + bin8(b"__ndarray__") + b"\xc3" + bin8(b"data") + bin8(data) + bin8(b"dtype") + fixstr(dtype)
            + bin8(b"shape") + bytes([0x90 | len(shape)]) + bytes(shape))


def test_arrays_and_scalars_pack_to_openpis_bytes():
    actions = np.array([[0.5, -1.0, 2.0], [3.0, 0.0, -0.25]], np.float32)
    assert pack({"actions": actions}) == (b"\x81" + fixstr("actions")
                                          + openpi_array("<f4", [2, 3], struct.pack("<6f", *actions.ravel())))
    frames = np.arange(24, dtype=np.uint8).reshape(2, 2, 2, 3)
    assert pack(frames) == openpi_array("|u1", [2, 2, 2, 3], bytes(range(24)))
    assert pack(np.array([True, False])) == openpi_array("|b1", [2], b"\x01\x00")
    assert pack(np.array(3, np.int64)) == openpi_array("<i8", [], struct.pack("<q", 3))  # 0-d: shape []
    strided = np.arange(6, dtype=np.int32).reshape(2, 3).T  # C-order bytes of the transposed view
    assert pack(strided) == openpi_array("<i4", [3, 2], struct.pack("<6i", 0, 3, 1, 4, 2, 5))
    assert pack(np.int64(7)) == b"\x83" + bin8(b"__npgeneric__") + b"\xc3" + bin8(b"data") + b"\x07" \
        + bin8(b"dtype") + fixstr("<i8")
    assert pack(np.float32(1.5)) == b"\x83" + bin8(b"__npgeneric__") + b"\xc3" + bin8(b"data") \
        + b"\xcb" + struct.pack(">d", 1.5) + bin8(b"dtype") + fixstr("<f4")
    assert pack(np.float64(0.1)) == b"\xcb" + struct.pack(">d", 0.1)  # a Python float to msgpack
    plain = b"\x83" + fixstr("prompt") + fixstr("go") + fixstr("seed") + b"\xc0" + fixstr("t") + b"\x92\x01\x02"
    assert pack({"prompt": "go", "seed": None, "t": (1, 2)}) == plain


def test_openpis_bytes_unpack_to_the_arrays():
    state = np.array([0.25, -2.0], np.float32)
    message = (b"\x83" + fixstr("frames") + openpi_array("|u1", [1, 1, 2, 3], bytes([0, 1, 2, 253, 254, 255]))
               + fixstr("state") + openpi_array("<f4", [2], state.tobytes()) + fixstr("prompt") + fixstr("open"))
    out = unpack(message)
    assert out["prompt"] == "open"
    assert out["frames"].dtype == np.uint8 and out["frames"].tolist() == [[[[0, 1, 2], [253, 254, 255]]]]
    assert out["state"].dtype == np.float32 and np.array_equal(out["state"], state)
    assert out["frames"].flags.writeable  # a copy, not a read-only view of the message
    big_endian = unpack(openpi_array(">f4", [2], struct.pack(">2f", 1.5, -3.0)))  # openpi on a big-endian host
    assert big_endian.dtype == np.float32 and big_endian.tolist() == [1.5, -3.0]
    scalar = unpack(b"\x83" + bin8(b"__npgeneric__") + b"\xc3" + bin8(b"data") + b"\x05" + bin8(b"dtype")
                    + fixstr("<i4"))
    assert type(scalar) is np.int32 and scalar == 5


class Chunks:
    """A policy whose chunk [12, 7] encodes the request: row t = seed * 100 + t + state[0]."""

    def act(self, frames, instruction, state, seed=None):
        if frames.dtype != np.uint8 or frames.shape[-1] != 3:
            raise ValueError("frames must be uint8 [P, H, W, 3]")
        rows = (seed or 0) * 100 + np.arange(12, dtype=np.float32) + state[0]
        return np.repeat(rows[:, None], 7, axis=1).astype(np.float32)


def test_an_openpi_style_session_on_the_raw_socket():
    """What WebsocketClientPolicy does: metadata first, binary request/reply, a text frame for an error."""
    metadata = {"frames_shape": [2, 4, 4, 3], "action_shape": [12, 7]}
    frames = np.zeros((2, 4, 4, 3), np.uint8)
    with PolicyServer(policy_handler(Chunks()), metadata=metadata) as server, \
            connect(server.url, compression=None, max_size=None) as ws:
        assert unpack(ws.recv(timeout=5)) == metadata
        ws.send(pack({"frames": frames, "state": np.array([0.5], np.float32), "prompt": "x", "seed": 1}))
        reply = unpack(ws.recv(timeout=5))
        assert reply["actions"].shape == (12, 7) and reply["actions"][3, 0] == 103.5
        ws.send(pack({"frames": frames.astype(np.float32), "state": np.zeros(1, np.float32), "prompt": "x"}))
        error = ws.recv(timeout=5)
        assert isinstance(error, str) and error == "ValueError: frames must be uint8 [P, H, W, 3]"
        ws.send(pack({"frames": frames, "state": np.zeros(1, np.float32), "instruction": "x"}))
        assert unpack(ws.recv(timeout=5))["actions"][0, 0] == 0.0  # the same connection still serves


def test_the_projects_client_imports_without_torch():
    code = ("import sys; sys.modules['torch'] = None\n"
            "from awam_dist.infer.client import PolicyClient\n"
            "assert not any(m == 'torch' or m.startswith('torch.') for m in sys.modules if sys.modules[m])\n")
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True, timeout=60)


# openpi-client itself, in its own environment

UNREACHABLE = ("NewConnectionError", "Failed to establish a new connection", "Temporary failure in name resolution",
               "Name or service not known", "Network is unreachable", "ConnectTimeout", "(from versions: none)")

OPENPI_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np
    from openpi_client import action_chunk_broker, websocket_client_policy

    sys.path.insert(0, sys.argv[2])  # the project's client needs only numpy, msgpack and websockets
    from awam_dist.infer.client import PolicyClient

    port = int(sys.argv[1])
    frames = np.zeros((2, 4, 4, 3), np.uint8)
    def obs(x, seed):
        return {"frames": frames, "state": np.array([x], np.float32), "prompt": "pick", "seed": seed}

    out = {}
    policy = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", port)
    out["metadata"] = policy.get_server_metadata()
    reply = policy.infer(obs(0.5, 1))
    out["keys"] = sorted(reply)
    out["chunk"] = reply["actions"].tolist()
    out["dtype"] = str(reply["actions"].dtype)
    try:
        policy.infer({"frames": frames, "prompt": "pick"})
    except RuntimeError as e:
        out["error"] = str(e)
    out["after_error"] = policy.infer(obs(0.0, 2))["actions"][0, 0].item()

    broker = action_chunk_broker.ActionChunkBroker(policy, action_horizon=4)
    out["broker"] = [broker.infer(obs(float(step), 3))["actions"].tolist() for step in range(8)]
    ours = action_chunk_broker.ActionChunkBroker(PolicyClient(f"ws://127.0.0.1:{port}"), action_horizon=4)
    out["ours"] = [ours.infer(obs(float(step), 4))["actions"].tolist() for step in range(6)]
    print(json.dumps(out))
""")


@pytest.fixture(scope="session")
def openpi_python(tmp_path_factory) -> Path:
    """A fresh virtual environment with only openpi-client (and typing_extensions, which it imports undeclared)."""
    venv = tmp_path_factory.mktemp("openpi_client_venv")
    subprocess.run([sys.executable, "-m", "venv", "--clear", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    pip = subprocess.run([str(python), "-m", "pip", "install", "--disable-pip-version-check", "--timeout", "20",
                          "--retries", "1", OPENPI_CLIENT, "typing_extensions"], env=env, capture_output=True,
                         text=True, timeout=300)
    if pip.returncode != 0:
        output = pip.stdout + pip.stderr
        if any(marker in output for marker in UNREACHABLE):
            shutil.rmtree(venv, ignore_errors=True)
            pytest.skip(f"the package registry is unreachable, cannot install {OPENPI_CLIENT}")
        raise AssertionError(f"pip could not install {OPENPI_CLIENT}:\n{output[-3000:]}")
    return python


@pytest.mark.slow
def test_openpi_client_drives_the_server(openpi_python):
    counter = {"calls": 0}
    chunks = Chunks()

    class Counting:
        def act(self, *args):
            counter["calls"] += 1
            return chunks.act(*args)

    metadata = {"frames_shape": [2, 4, 4, 3], "state_dim": 1, "action_shape": [12, 7], "control_hz": 20.0}
    with PolicyServer(policy_handler(Counting()), metadata=metadata) as server:
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
        run = subprocess.run([str(openpi_python), "-c", OPENPI_SCRIPT, str(server.port), str(REPO)], env=env,
                             capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["metadata"] == metadata
    assert out["keys"] == ["actions", "server_timing"] and out["dtype"] == "float32"
    assert out["chunk"] == Chunks().act(np.zeros((1, 1, 1, 3), np.uint8), "", np.array([0.5]), 1).tolist()
    assert out["error"].startswith("Error in inference server:\nValueError: bad request keys (missing ['state'])")
    assert out["after_error"] == 200.0
    # receding horizon: 4 actions of the chunk asked at step 0 (state 0), then of the one asked at step 4 (state 4)
    assert [row[0] for row in out["broker"]] == [300.0, 301.0, 302.0, 303.0, 304.0, 305.0, 306.0, 307.0]
    assert [row[0] for row in out["ours"]] == [400.0, 401.0, 402.0, 403.0, 404.0, 405.0]
    assert all(len(row) == 7 for row in out["broker"])
    assert counter["calls"] == 1 + 1 + 2 + 2  # infer, after_error, the two brokers' chunks (the bad request never ran)


OPENPI_POLICY_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np
    from openpi_client import websocket_client_policy

    port, folder = int(sys.argv[1]), sys.argv[2]
    policy = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", port)
    obs = {"frames": np.load(folder + "/frames.npy"), "state": np.load(folder + "/state.npy"),
           "prompt": "press the button", "seed": 5}
    np.save(folder + "/actions.npy", policy.infer(obs)["actions"])
    print(json.dumps(policy.get_server_metadata()))
""")


@pytest.mark.slow
def test_openpi_client_gets_the_real_policys_chunk_from_a_bundle(openpi_python, toy_run, tmp_path):
    from awam_dist.infer.policy import load_policy
    from tools.export import export_bundle

    bundle = export_bundle(toy_run, tmp_path / "bundle", "fp32",
                           sampler={"world_steps": 2, "action_steps": 2, "refine_steps": 2})
    policy = load_policy(bundle)
    m = policy.cfg.model
    frames = np.random.default_rng(3).integers(0, 256, (m.history_frames, m.image_height, m.image_width, 3),
                                               dtype=np.uint8)
    state = np.full(m.action.state_dim, 0.1, np.float32)
    np.save(tmp_path / "frames.npy", frames)
    np.save(tmp_path / "state.npy", state)
    expected = policy.act(frames, "press the button", state, seed=5)
    with PolicyServer(policy_handler(policy), metadata=policy.metadata()) as server:
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
        run = subprocess.run([str(openpi_python), "-c", OPENPI_POLICY_SCRIPT, str(server.port), str(tmp_path)],
                             env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-3000:]
    metadata = json.loads(run.stdout.strip().splitlines()[-1])
    assert metadata["frames_shape"] == [m.history_frames, m.image_height, m.image_width, 3]
    assert metadata["action_shape"] == [12, 7] and metadata["state_dim"] == 7 and metadata["control_hz"] == 20.0
    assert metadata["sampler"]["world_steps"] == 2 and metadata["model"]["step"] == 2
    actions = np.load(tmp_path / "actions.npy", allow_pickle=False)
    assert actions.dtype == np.float32 and np.array_equal(actions, expected)
