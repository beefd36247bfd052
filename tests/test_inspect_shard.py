"""tools/inspect_shard.py: printed report, one PNG per good sample, bad samples named and skipped.

A tiny data set directory in the builder's layout (OUT/robot/*.tar, OUT/encoders, OUT/stats.json,
OUT/build.json) holds one shard with a human, a robot and a bad sample (afd.npy of the wrong
shape); the tool runs in-process with the tiny VAE (decoded pictures) and without it
(false-colour latents).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from awam_dist.data.encoders import FrozenEncoders
from awam_dist.data.sampler import HUMAN, ROBOT
from awam_dist.data.shard_format import ShardWriter
from awam_dist.data.stats import compute_stats, write_stats
from awam_dist.data.synthetic import random_shard_sample
from tests.conftest import TOY, toy_config
from tools import inspect_shard

M = toy_config().model
GOOD = ("human-0000", "robot-0001")
BAD = "bad-0002"


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("data")
    rng = np.random.default_rng(0)
    human, robot = random_shard_sample(rng, M, HUMAN), random_shard_sample(rng, M, ROBOT)
    robot["meta"].update(task="reach-v3", camera="corner", current_frame=4, afd_valid=[True] * 11 + [False])
    bad = random_shard_sample(rng, M, HUMAN)
    bad["afd"] = bad["afd"][:, :-1]  # one row short
    with ShardWriter(out / "robot" / "toy-%06d.tar") as writer:
        for key, sample in zip((*GOOD, BAD), (human, robot, bad)):
            writer.write(key, sample)
    write_stats(out / "stats.json", {"toy": compute_stats(robot["action"][None], robot["state"][None])})
    (out / "build.json").write_text(json.dumps({"config": str(TOY)}))
    FrozenEncoders.tiny(M).save(out / "encoders")
    return out


def run(argv: list[str], capsys) -> tuple[int, str]:
    status = inspect_shard.main([str(a) for a in argv])
    return status, capsys.readouterr().out


def check_pngs(out: Path) -> list[Image.Image]:
    paths = sorted(out.glob("*.png"))
    assert [p.stem.split("_", 1)[1] for p in paths] == list(GOOD)  # the bad sample gets none
    images = []
    for path in paths:
        with Image.open(path) as image:
            image.load()
            images.append(image)
    for image in images:
        assert image.mode == "RGB" and image.width >= 640 and image.height >= 3 * inspect_shard.CELL
    return images


def test_decoded_pictures_report_and_bad_sample(data_dir, tmp_path, capsys):
    status, printed = run([data_dir / "robot" / "toy-000000.tar", "--out", tmp_path / "png"], capsys)
    assert status == 0
    assert f"VAE {data_dir / 'encoders' / 'vae'}" in printed and "false-colour" not in printed
    assert f"config {TOY}" in printed  # from build.json
    assert BAD in printed and "afd.npy" in printed and "shape" in printed
    assert "summary: 3 samples read: 2 good (human 1, robot 1), 1 bad; 2 PNGs written" in printed
    assert "task='reach-v3'" in printed and "afd_valid=111111111110" in printed
    assert "action.npy" in printed and "float32" in printed and "normalised: action" in printed
    human, robot = check_pngs(tmp_path / "png")
    frames = 1 + (M.history_slots + M.future_slots - 1) * M.frames_per_slot
    assert human.width >= inspect_shard.LABEL_WIDTH + frames * inspect_shard.CELL  # 17 decoded frames in a row
    assert robot.height > human.height  # the action plot row
    pixels = np.asarray(robot)
    assert pixels.std() > 10  # not a blank canvas


def test_false_colour_without_encoders_and_limit(data_dir, tmp_path, capsys):
    bare = tmp_path / "bare" / "robot"
    bare.mkdir(parents=True)
    shutil.copy(data_dir / "robot" / "toy-000000.tar", bare / "toy-000000.tar")
    status, printed = run([bare / "toy-000000.tar", "--out", tmp_path / "png", "--config", TOY], capsys)
    assert status == 0 and "none: false-colour latents" in printed and BAD in printed
    human, _ = check_pngs(tmp_path / "png")
    assert human.width < inspect_shard.LABEL_WIDTH + 17 * inspect_shard.CELL  # 5 latent slots, not 17 frames

    status, printed = run([bare / "toy-000000.tar", "--out", tmp_path / "one", "--config", TOY, "--limit", "1"],
                          capsys)
    assert status == 0 and "stopped at --limit 1" in printed and len(list((tmp_path / "one").glob("*.png"))) == 1


def test_unreadable_shard(tmp_path, capsys):
    broken = tmp_path / "robot" / "x.tar"
    broken.parent.mkdir()
    broken.write_bytes(b"not a tar archive")
    status, printed = run([broken, "--out", tmp_path / "png", "--config", TOY], capsys)
    assert status == 2
