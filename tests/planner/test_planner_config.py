"""Presets, the registry and parameter counts against the reference table."""

from __future__ import annotations

import pytest

from gradcurriculum.planner import PRESETS, PlannerConfig, build_model, get_preset, parameter_counts, scope_parameters

# gameformer.md section 2, paper configuration (3 encoder layers, 2 interaction levels).
PAPER_COUNTS = {
    "ego_lstm": 797_696,
    "neighbor_lstm": 801_792,
    "lane_mlp": 41_856,
    "crosswalk_mlp": 41_600,
    "fusion": 2_369_280,
    "encoder": 4_052_224,
    "level_0": 1_106_369,
    "level_1": 1_891_777,
    "level_2": 1_891_777,
    "future_encoder": 17_024,
    "decoder": 4_906_947,
    "planning_head": 1_003_808,
    "total": 9_962_979,
}


def test_paper_parameter_counts_match_the_reference_table():
    counts = parameter_counts(build_model("paper"))
    assert counts == PAPER_COUNTS


def test_paper_counts_of_the_building_blocks():
    model = build_model("paper")
    n = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert n(model.encoder.fusion[0].attn) == 263_168  # nn.MultiheadAttention's layout
    assert n(model.encoder.fusion[0]) == 789_760
    assert n(model.decoder.level0.cross) == 789_760
    assert n(model.decoder.level0.head) == 312_257
    assert n(model.decoder.level0.mode_embedding) + n(model.decoder.level0.agent_embedding) == 4_352
    assert n(model.planning_head.route_encoder) == 41_600
    assert n(model.planning_head.controls) == 172_448


def test_release_class_defaults_give_the_documented_total():
    assert parameter_counts(build_model("paper", encoder_layers=6, levels=3))["total"] == 14_224_036


def test_components_add_up():
    for name in PRESETS:
        c = parameter_counts(build_model(name))
        assert c["encoder"] == sum(c[k] for k in ("ego_lstm", "neighbor_lstm", "lane_mlp", "crosswalk_mlp", "fusion"))
        levels = sum(c[f"level_{k}"] for k in range(PRESETS[name].levels + 1))
        assert c["decoder"] == levels + c.get("future_encoder", 0)
        assert c["total"] == c["encoder"] + c["decoder"] + c["planning_head"]


def test_scopes_select_parameters_by_prefix():
    model = build_model("tiny")
    counts = parameter_counts(model)
    head = scope_parameters(model, "planning_head")
    assert head and all(n.startswith("planning_head.") for n in head)
    assert sum(p.numel() for p in head.values()) == counts["planning_head"]
    assert sum(p.numel() for p in scope_parameters(model, "heads").values()) == counts["decoder"] + counts[
        "planning_head"]
    assert len(scope_parameters(model, "all")) == len(list(model.parameters()))
    with pytest.raises(KeyError):
        scope_parameters(model, "nope")


def test_presets_are_copies_and_validated():
    a = get_preset("tiny")
    a.d_model = 999
    assert get_preset("tiny").d_model != 999
    assert get_preset("cpu", dropout=0.0).dropout == 0.0
    with pytest.raises(KeyError):
        get_preset("huge")
    with pytest.raises(ValueError):
        PlannerConfig(d_model=30, heads=4)


def test_cpu_preset_is_much_smaller_than_paper():
    assert parameter_counts(build_model("cpu"))["total"] < parameter_counts(build_model("paper"))["total"] / 3


def test_config_works_as_an_omegaconf_structured_config():
    omegaconf = pytest.importorskip("omegaconf")
    cfg = omegaconf.OmegaConf.merge(omegaconf.OmegaConf.structured(get_preset("tiny")), {"levels": 2})
    model = build_model(omegaconf.OmegaConf.to_object(cfg))
    assert model.config.levels == 2 and len(model.decoder.levels) == 2
