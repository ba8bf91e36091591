import pytest
from omegaconf import OmegaConf

from gradcurriculum.config import SCHEDULES, ConfigError, TrainConfig, load_config, planner_config

REQ = ["data=d", "out=o"]


def test_schedule_presets_match_the_paper_and_the_release():
    paper = load_config("paper", REQ)
    assert (paper.lr, paper.weight_decay, paper.batch_size, paper.accumulate, paper.epochs) == (1e-4, 1e-4, 8, 4, 20)
    assert (paper.lr_schedule, paper.lr_step_epochs, paper.lr_gamma, paper.grad_clip) == ("step", 5, 0.5, 5.0)
    rel = load_config("release", REQ)
    assert (rel.weight_decay, rel.batch_size, rel.accumulate, rel.lr_schedule) == (0.01, 32, 1, "multistep")
    assert rel.lr_milestones == [10, 12, 14, 16, 18] and rel.schedule == "release"
    assert set(SCHEDULES) == {"paper", "release"}


def test_overrides_are_typed():
    cfg = load_config("paper", [*REQ, "epochs=3", "lr=0.5", "devices=2", "lr_milestones=[2,4]", "deterministic=false"])
    assert cfg.epochs == 3 and cfg.lr == 0.5 and cfg.devices == "2" and cfg.lr_milestones == [2, 4]
    assert cfg.deterministic is False


@pytest.mark.parametrize("override, key", [
    ("epochs=abc", "epochs"),  # wrong type
    ("bogus=1", "bogus"),  # unknown key
    ("weighting=both", "weighting"),  # bad choice
    ("precision=fp8", "precision"),
    ("preset=huge", "preset"),
    ("batch_size=0", "batch_size"),
    ("planner_overrides.dropout=abc", "dropout"),
    ("planner_overrides.nonsense=1", "nonsense"),
    ("deterministic=maybe", "deterministic"),
])
def test_bad_override_names_the_key(override, key):
    with pytest.raises(ConfigError, match=key):
        load_config("paper", [*REQ, override])


def test_malformed_and_missing():
    with pytest.raises(ConfigError, match="key=value"):
        load_config("paper", [*REQ, "epochs"])
    with pytest.raises(ConfigError, match="data"):
        load_config("paper", ["out=o"])
    with pytest.raises(ConfigError, match="unknown schedule"):
        load_config("fastest", REQ)


def test_yaml_config_and_repo_example(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("schedule: release\npreset: tiny\nepochs: 3\n")
    cfg = load_config(p, REQ)
    assert (cfg.preset, cfg.epochs, cfg.weight_decay) == ("tiny", 3, 0.01)  # release values under the file's
    p.write_text("epochs: [1\n")
    with pytest.raises(ConfigError, match="YAML"):
        load_config(p, REQ)
    from pathlib import Path
    example = Path(__file__).resolve().parents[2] / "configs" / "train_cpu.yaml"
    assert "gradcurriculum train" in example.read_text().splitlines()[2]
    assert load_config(example, REQ).preset == "cpu"


def test_planner_overrides_apply():
    cfg = load_config("paper", [*REQ, "preset=tiny", "planner_overrides.dropout=0.0"])
    assert planner_config(cfg).dropout == 0.0
    assert OmegaConf.structured(TrainConfig).planner_overrides == {}
