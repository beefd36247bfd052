"""Checkpoint selection and the pieces of the engine that need no process group."""

import json
import logging
import shutil

import pytest

from awam_dist.config import CheckpointConfig, OptimConfig
from awam_dist.distributed.checkpoint import Checkpointer
from awam_dist.distributed.verify import COMPLETE, completeness_problem
from awam_dist.distributed.optim import decays, lr_factor, parameter_groups
from tests.conftest import random_model


def fake_checkpoint(root, step, payload=b"x" * 100, complete=True):
    path = root / "checkpoints" / f"step_{step:08d}"
    path.mkdir(parents=True)
    (path / "__0_0.distcp").write_bytes(payload)
    (path / ".metadata").write_bytes(b"m")
    if complete:
        files = {p.name: p.stat().st_size for p in path.iterdir()}
        (path / COMPLETE).write_text(json.dumps({"step": step, "world_size": 2, "files": files}))
    return path


def test_resume_auto_takes_the_newest_complete_checkpoint(tmp_path, caplog):
    fake_checkpoint(tmp_path, 4)
    good = fake_checkpoint(tmp_path, 8)
    fake_checkpoint(tmp_path, 12, complete=False)  # the save never finished
    truncated = fake_checkpoint(tmp_path, 16)
    (truncated / "__0_0.distcp").write_bytes(b"x" * 50)
    (tmp_path / "checkpoints" / ".tmp-step_00000020").mkdir()
    checkpointer = Checkpointer(tmp_path, CheckpointConfig(), rank=0, world_size=1)
    assert checkpointer.resolve("auto") == good
    assert "has 50 bytes, 100 were written" in caplog.text and "complete.json is missing" in caplog.text
    assert checkpointer.resolve("never") is None
    with pytest.raises(RuntimeError, match="cannot resume: .*not a complete checkpoint"):
        checkpointer.resolve(str(truncated))


def test_a_crash_before_latest_is_rewritten_loses_nothing(tmp_path):
    fake_checkpoint(tmp_path, 4)
    newer = fake_checkpoint(tmp_path, 8)
    (tmp_path / "checkpoints" / "latest").write_text("step_00000004\n")  # step 8 renamed into place, then a crash
    assert Checkpointer(tmp_path, CheckpointConfig(), rank=0, world_size=1).resolve("auto") == newer


def test_resuming_from_an_older_checkpoint_branches_the_run(tmp_path, monkeypatch):
    older, newer = fake_checkpoint(tmp_path, 4), fake_checkpoint(tmp_path, 8)
    checkpointer = Checkpointer(tmp_path, CheckpointConfig(), rank=0, world_size=1)
    assert checkpointer.resolve(str(older)) == older
    assert not newer.exists() and (tmp_path / "checkpoints" / "abandoned" / newer.name).is_dir()
    assert (tmp_path / "checkpoints" / "latest").read_text().strip() == older.name
    fake_checkpoint(tmp_path, 6)
    monkeypatch.setenv("TORCHELASTIC_RESTART_COUNT", "1")  # a launcher restart continues, not branches again
    assert checkpointer.resolve(str(older)).name == "step_00000006"


def test_rank_state_round_trips():
    import random

    import torch

    from awam_dist.distributed.checkpoint import rng_state, set_rng_state

    state = rng_state()
    expected = (torch.rand(3), random.random())
    torch.rand(5), random.random()
    set_rng_state(state)
    assert torch.equal(torch.rand(3), expected[0]) and random.random() == expected[1]


def test_resume_auto_without_checkpoints_starts_fresh(tmp_path):
    assert Checkpointer(tmp_path, CheckpointConfig(), rank=0, world_size=1).resolve("auto") is None


def test_completeness_names_the_problem(tmp_path):
    path = fake_checkpoint(tmp_path, 1)
    assert completeness_problem(path) is None
    (path / ".metadata").unlink()
    assert completeness_problem(path) == ".metadata is missing"
    (path / COMPLETE).write_text("{not json")
    assert "unreadable" in completeness_problem(path)


def test_lr_schedule_boundaries():
    cfg = OptimConfig(lr=1.0, warmup_steps=4, schedule="cosine", min_lr_ratio=0.1)
    assert [lr_factor(s, cfg, 14) for s in range(4)] == [0.25, 0.5, 0.75, 1.0]
    assert lr_factor(4, cfg, 14) == pytest.approx(1.0)
    assert lr_factor(9, cfg, 14) == pytest.approx(0.55)  # half way: (1 + 0.1) / 2
    assert lr_factor(14, cfg, 14) == pytest.approx(0.1) and lr_factor(20, cfg, 14) == pytest.approx(0.1)
    constant = OptimConfig(warmup_steps=0)
    assert {lr_factor(s, constant, 10) for s in range(12)} == {1.0}


def test_weight_decay_skips_norms_biases_modulation_and_embeddings():
    model = random_model()
    names = {n for n, p in model.named_parameters() if not decays(n, p)}
    assert "world.afd_embedding" in names and "world.blocks.0.modulation" in names
    assert "world.blocks.0.norm3.weight" in names and "world.blocks.0.self_attn.q.bias" in names
    assert "world.blocks.0.self_attn.q.weight" not in names and "world.patch_embedding.weight" not in names
    model.world.requires_grad_(False)
    groups = parameter_groups(model, 0.1)
    grouped = {id(p) for g in groups for p in g["params"]}
    assert grouped == {id(p) for p in model.parameters() if p.requires_grad}
    assert [g["weight_decay"] for g in groups] == [0.1, 0.0]


@pytest.mark.parametrize("implementation", ["foreach", "for_loop"])
def test_eager_optimizer_state_equals_lazy_state_at_a_late_first_gradient(implementation):
    """A parameter first trained at step 3 (the Action Expert after warmup) updates exactly as with AdamW's lazy
    state: step count, bias correction and weight decay as if its state were created at that gradient."""
    import torch

    from awam_dist.distributed.optim import build_optimizer

    cfg = OptimConfig(lr=1e-2, weight_decay=0.1, implementation=implementation)
    torch.manual_seed(0)
    early, late = torch.nn.Linear(4, 4), torch.nn.Linear(4, 4)
    model = torch.nn.Sequential(early, late)
    lazy_model = __import__("copy").deepcopy(model)
    eager = build_optimizer(model, cfg)
    assert all(float(eager.state[p]["step"]) == 0 for p in model.parameters())
    groups = parameter_groups(lazy_model, cfg.weight_decay)
    lazy = torch.optim.AdamW(groups, lr=cfg.lr, eps=cfg.eps, **({"foreach": implementation == "foreach"}))
    for step in range(6):
        for m, opt in ((model, eager), (lazy_model, lazy)):
            x = torch.randn(8, 4, generator=torch.Generator().manual_seed(step))
            out = m[0](x) if step < 3 else m(x)  # the second layer has no gradient in steps 0-2
            out.square().mean().backward()
            opt.step()
            opt.zero_grad(set_to_none=True)
    for a, b in zip(model.parameters(), lazy_model.parameters()):
        assert torch.equal(a, b)
    assert [float(eager.state[p]["step"]) for p in late.parameters()] == [3.0, 3.0]


def test_a_checkpoint_without_state_for_untrained_parameters_still_loads(tmp_path):
    """Checkpoints written before optimiser state was created eagerly lack the entries of parameters that had not
    trained yet (the Action Expert during warmup): they load, and those parameters start with fresh state."""
    import warnings

    import torch
    import torch.distributed.checkpoint as dcp

    from awam_dist.distributed.checkpoint import OptimizerState
    from awam_dist.distributed.optim import build_optimizer

    warnings.filterwarnings("ignore", message="torch.distributed is disabled")
    cfg = OptimConfig(lr=1e-2, implementation="for_loop")
    torch.manual_seed(0)
    old = torch.nn.Sequential(torch.nn.Linear(3, 3), torch.nn.Linear(3, 3))
    lazy = torch.optim.AdamW(parameter_groups(old, cfg.weight_decay), lr=cfg.lr, foreach=False)
    for _ in range(2):  # only the first layer trains, as the World before the Action phase
        old[0](torch.randn(4, 3)).sum().backward()
        lazy.step()
        lazy.zero_grad()
    dcp.save({"optim": OptimizerState(old, lazy)}, checkpoint_id=str(tmp_path))
    (tmp_path / COMPLETE).write_text(json.dumps({"step": 2, "world_size": 1, "files": {}}))

    new = torch.nn.Sequential(torch.nn.Linear(3, 3), torch.nn.Linear(3, 3))
    new.load_state_dict(old.state_dict())
    eager = build_optimizer(new, cfg)
    Checkpointer(tmp_path, CheckpointConfig(), 0, 1).load(tmp_path, {"optim": OptimizerState(new, eager)})
    for p_old, p_new in zip(old[0].parameters(), new[0].parameters()):
        assert float(eager.state[p_new]["step"]) == 2 and torch.equal(eager.state[p_new]["exp_avg"],
                                                                         lazy.state[p_old]["exp_avg"])
    for p in new[1].parameters():
        assert float(eager.state[p]["step"]) == 0 and not eager.state[p]["exp_avg"].any()


def scored_checkpoint(root, step, value, metric="val/all/robot/loss_action"):
    path = fake_checkpoint(root, step)
    meta = json.loads((path / COMPLETE).read_text())
    (path / COMPLETE).write_text(json.dumps({**meta, "score": {metric: value}}))
    return path


def test_best_names_the_best_scored_checkpoint_and_survives_pruning(tmp_path):
    from awam_dist.distributed.checkpoint import BEST, model_checkpoint

    cfg = CheckpointConfig(keep=2, best_metric="val/all/robot/loss_action", best_mode="min")
    checkpointer = Checkpointer(tmp_path, cfg, 0, 1)
    for step, value in ((2, 0.9), (4, 0.5), (6, 0.7), (8, 0.8)):
        scored_checkpoint(tmp_path, step, value)
        checkpointer._update_best()
        checkpointer._prune()
    root = tmp_path / "checkpoints"
    assert sorted(p.name for p in root.glob("step_*")) == ["step_00000004", "step_00000006", "step_00000008"]
    best = json.loads((root / BEST).read_text())
    assert best == {"checkpoint": "step_00000004", "metric": "val/all/robot/loss_action", "value": 0.5, "mode": "min"}
    assert model_checkpoint(root / BEST) == root / "step_00000004"  # what run.init_from, export and policies take
    # Branching back to step 6 moves step 8 aside; branching to step 4 (the best) keeps it best.
    checkpointer._adopt(root / "step_00000006")
    assert checkpointer.best() == root / "step_00000004" and (root / "abandoned" / "step_00000008").is_dir()
    scored_checkpoint(tmp_path, 10, 0.4)
    checkpointer._update_best()
    assert checkpointer.best() == root / "step_00000010"
    checkpointer._adopt(root / "step_00000004")  # step 10, the best, moves aside: best is recomputed
    assert checkpointer.best() == root / "step_00000004"


def test_init_from_a_run_directory_takes_its_best_else_its_newest_with_a_warning(tmp_path, caplog):
    from awam_dist.distributed.checkpoint import BEST, init_source

    checkpointer = Checkpointer(tmp_path, CheckpointConfig(keep=5, best_metric="val/all/robot/loss_action"), 0, 1)
    root = tmp_path / "checkpoints"
    for step, value in ((2, 0.3), (4, 0.6)):
        scored_checkpoint(tmp_path, step, value)
    with caplog.at_level(logging.WARNING):
        assert init_source(tmp_path) == (root / "step_00000004").resolve()  # no best yet: the newest, said aloud
    assert "has no checkpoints/best" in caplog.text and "newest complete checkpoint, step_00000004" in caplog.text
    checkpointer._update_best()
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        assert init_source(tmp_path) == (root / "step_00000002").resolve()  # the selected one, not the newest
        assert init_source(root / BEST) == (root / "step_00000002").resolve()
        assert init_source(root / "step_00000004") == (root / "step_00000004").resolve()  # named: as named
    assert caplog.text == ""
    shutil.rmtree(root / "step_00000002")  # best names a checkpoint that is gone
    with caplog.at_level(logging.WARNING):
        assert init_source(tmp_path) == (root / "step_00000004").resolve()
    assert "checkpoints/best is unusable" in caplog.text


def test_best_mode_max_and_unscored_checkpoints(tmp_path):
    cfg = CheckpointConfig(keep=5, best_metric="val_acc", best_mode="max")
    checkpointer = Checkpointer(tmp_path, cfg, 0, 1)
    fake_checkpoint(tmp_path, 1)  # no score: never best
    scored_checkpoint(tmp_path, 2, 0.1, "val_acc")
    scored_checkpoint(tmp_path, 3, 0.3, "val_acc")
    checkpointer._update_best()
    assert checkpointer.best() == tmp_path / "checkpoints" / "step_00000003"
