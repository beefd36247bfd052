"""Config loading: merging, overrides, and errors that name the key."""

from __future__ import annotations

from dataclasses import asdict

import pytest

from awam_dist.config import ConfigError, load_config, to_yaml
from tests.conftest import CONFIGS, TOY


def test_model_configs_load():
    toy = load_config(TOY)
    full = load_config(CONFIGS / "model" / "awam_5b.yaml")
    assert toy.model.world.num_layers <= 4 and full.model.world.dim == 3072
    assert full.model.action.dim == 1024 and full.model.world.num_heads * 128 == 3072
    assert "dim: 3072" in to_yaml(full)


def test_overrides_are_typed():
    cfg = load_config(TOY, ["model.world.num_layers=3", "model.action.num_layers=3",
                                                 "model.loss.afd=0.5", "model.streams.heat=false"])
    assert cfg.model.world.num_layers == 3 and cfg.model.loss.afd == 0.5 and cfg.model.streams.heat is False


def test_unknown_key_names_the_valid_ones():
    with pytest.raises(ConfigError) as err:
        load_config(TOY, ["model.world.dimm=3"])
    msg = str(err.value)
    assert "model.world.dimm" in msg and "did you mean 'dim'" in msg and "ffn_dim" in msg and "num_heads" in msg


def test_unknown_key_in_a_file(tmp_path):
    (tmp_path / "bad.yaml").write_text(f"defaults: [{TOY}]\nmodel:\n  streems: {{}}\n")
    with pytest.raises(ConfigError, match=r"unknown config key 'model\.streems'.*did you mean 'streams'"):
        load_config(tmp_path / "bad.yaml")


def test_wrong_type_names_the_key():
    with pytest.raises(ConfigError, match=r"model\.world\.dim"):
        load_config(TOY, ["model.world.dim=wide"])


def test_missing_required_value_names_it(tmp_path):
    (tmp_path / "partial.yaml").write_text("model:\n  latent_channels: 16\n")
    with pytest.raises(ConfigError, match=r"required config values missing: .*model\.world\.dim"):
        load_config(tmp_path / "partial.yaml")


def test_defaults_are_merged_in_order(tmp_path):
    (tmp_path / "child.yaml").write_text(
        f"defaults: [{TOY}]\nrun:\n  seed: 5\n"
        "model:\n  loss:\n    heat: 0.25\n")
    cfg = load_config(tmp_path / "child.yaml")
    assert cfg.run.seed == 5 and cfg.model.loss.heat == 0.25 and cfg.model.world.dim == 64


def test_cross_field_checks():
    with pytest.raises(ConfigError, match="num_layers must equal"):
        load_config(TOY, ["model.action.num_layers=3"])
    load_config(TOY, ["model.action.num_layers=3", "model.streams.late_fusion=true"])
    with pytest.raises(ConfigError, match="codec.channels"):
        load_config(TOY, ["model.codec.channels=[8,16]"])
    with pytest.raises(ConfigError, match="heat_to_action needs"):
        load_config(TOY, ["model.streams.heat=false", "model.streams.heat_to_action=true"])
    with pytest.raises(ConfigError, match="not of the form"):
        load_config(TOY, ["model.world.dim"])
    with pytest.raises(ConfigError, match="not found"):
        load_config(CONFIGS / "model" / "nope.yaml")


def test_engine_keys_name_their_valid_values():
    with pytest.raises(ConfigError, match=r"'dist.backend' is 'fsdp'; valid values: fsdp2, deepspeed"):
        load_config(TOY, ["dist.backend=fsdp"])
    with pytest.raises(ConfigError, match=r"unknown config key 'train.step' \(did you mean 'steps'\?\)"):
        load_config(TOY, ["train.step=3"])
    with pytest.raises(ConfigError, match="train.stop_at"):
        load_config(TOY, ["train.steps=4", "train.stop_at=5"])
    cfg = load_config(TOY, ["dist.mesh=hsdp", "train.freeze=[world,codec]"])
    assert cfg.dist.mesh == "hsdp" and cfg.train.freeze == ["world", "codec"]


# The paper's ablation rows (docs/ablations.md): the model rows hold for both stages (a Stage II run continues its
# Stage I model), the data rows for Stage I, the post-training row for Stage II.
MODEL_ROWS = {"no_affordance": "w/o Affordance", "no_scalar_affordance": "w/o Scalar Affordance",
              "no_heat": "w/o Affordance Heatmap", "heat_to_action": "open heat-to-action attention",
              "late_fusion": "late fusion", "independent_pipeline": "independent World -> Action",
              "no_human_no_affordance": "w/o Human & Afd"}
STAGE1_ROWS = {"no_human_data": "w/o Human, human-data scaling 0%", **{
    f"human_data_{p}": f"human-data scaling {p}%" for p in (20, 40, 60, 80)}}
STAGE2_ROWS = {"no_predicted_world_stage2": "w/o predicted-World post-training"}
PAPER_CONFIGS = ("stage1_paper.yaml", "stage2_robocasa.yaml", "stage2_calvin.yaml")  # where the paper ablated
ROW_CONFIGS = [(config, row) for config in PAPER_CONFIGS
               for row in [*MODEL_ROWS, *(STAGE2_ROWS if config.startswith("stage2") else STAGE1_ROWS)]]


def test_every_ablation_layer_is_a_paper_row():
    assert {p.stem for p in (CONFIGS / "ablations").glob("*.yaml")} == {*MODEL_ROWS, *STAGE1_ROWS, *STAGE2_ROWS}


@pytest.mark.parametrize(("config", "row"), ROW_CONFIGS)
def test_every_ablation_row_composes_with_every_paper_config(config, row):
    """Each row of the paper's ablation and human-data scaling tables is a layer that loads and validates over each
    paper config of its stage (RoboCasa and CALVIN carry affordance targets from object state, so the
    predicted-World row runs there), and changes what the row says."""
    cfg = load_config(CONFIGS / config)
    layered = load_config([CONFIGS / config, CONFIGS / "ablations" / f"{row}.yaml"])
    s, d = layered.model.streams, layered.data
    expected = {
        "no_affordance": not s.afd and not s.heat and layered.schedule.calibration_steps == 0,
        "no_scalar_affordance": not s.afd and s.heat, "no_heat": s.afd and not s.heat, "heat_to_action": s.heat_to_action,
        "late_fusion": s.late_fusion, "independent_pipeline": s.independent_pipeline,
        "no_human_no_affordance": not s.afd and not s.heat and d.robot_fraction == 1.0,
        "no_human_data": d.robot_fraction == 1.0 and layered.train.grad_accum * d.robot_fraction
        == cfg.train.grad_accum * cfg.data.robot_fraction,
        "no_predicted_world_stage2": layered.schedule.stage2_predicted_fraction == 0.0,
        **{f"human_data_{p}": d.human_subset == p / 100 and d.robot_fraction == cfg.data.robot_fraction
           for p in (20, 40, 60, 80)},
    }
    assert expected[row], (row, config)
    if row == "no_human_no_affordance":  # exactly its two layers
        both = load_config([CONFIGS / config, CONFIGS / "ablations" / "no_human_data.yaml",
                            CONFIGS / "ablations" / "no_affordance.yaml"])
        assert asdict(both) == asdict(layered)


STAGE_CONFIGS = sorted(p.name for p in CONFIGS.glob("stage*.yaml") if p.name != "stage2_base.yaml")


@pytest.mark.parametrize("name", STAGE_CONFIGS)
def test_stage_configs_load_and_layer_every_ablation(name):
    cfg = load_config(CONFIGS / name)
    assert cfg.schedule.stage == name[:6]
    small = "toy" in name or "small" in name  # CPU-scale configs (toy, the policy benchmark's small)
    if "paper" in name or name.startswith("stage2_") and not small:
        assert cfg.model.world.dim == 3072 and cfg.dist.mesh == "hsdp" and cfg.dist.param_dtype == "bf16"
    if cfg.schedule.stage == "stage2":
        assert cfg.train.freeze == ["world", "codec"] and cfg.run.init_from and cfg.data.robot_fraction == 1.0
        if not small:
            assert cfg.optim.lr == 1e-5 and cfg.train.steps == 10000
    unlabelled = any(not s.has_affordance for s in cfg.data.sources)
    for ablation in sorted((CONFIGS / "ablations").glob("*.yaml")):
        if ("stage2" in ablation.name) == (cfg.schedule.stage == "stage2") or ablation.stem in MODEL_ROWS:
            if ablation.name == "no_predicted_world_stage2.yaml" and unlabelled:  # its labels come from predictions
                with pytest.raises(ConfigError, match="needs labelled robot data"):
                    load_config([CONFIGS / name, ablation])
                continue
            load_config([CONFIGS / name, ablation])
