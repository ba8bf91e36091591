"""TracIn engines agree with the loop reference, captum, checkpoint weighting, sign, shards, bad input.

Agreement is the README's claim, checked here: ``jvp`` and ``vmap`` match ``loop``, and all three
match captum's TracInCP, to a max relative error of ``AGREE_REL`` (float32 maths; measured 1e-7 to 1e-6).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gradcurriculum.valuation.checkpoints import SchemaMismatchError, load_checkpoint
from gradcurriculum.valuation.scores import ScoreError
from gradcurriculum.valuation.tracin import merge_shards, score_tracin, tracin_at_checkpoint

AGREE_REL = 1e-5


def rel_err(a, b) -> float:
    """Max relative error: the largest absolute difference over the largest absolute reference value."""
    return float(np.abs(np.asarray(a) - np.asarray(b)).max() / np.abs(np.asarray(b)).max())


@pytest.fixture(scope="module")
def loop_scores(vstore, ckpts):
    return score_tracin(vstore, ckpts[:1], engine="loop", batch_size=4, progress=False)


@pytest.mark.parametrize("engine", ["jvp", "vmap"])
def test_fast_engines_match_loop_tiny(vstore, ckpts, loop_scores, engine):
    t = score_tracin(vstore, ckpts[:1], engine=engine, batch_size=4, progress=False)
    assert list(t.ids) == list(loop_scores.ids)
    assert rel_err(t.frame["score"], loop_scores.frame["score"]) <= AGREE_REL
    assert t.meta["engine"] == engine and t.meta["method"] == "tracin"


@pytest.mark.slow
@pytest.mark.parametrize("engine", ["jvp", "vmap"])
def test_fast_engines_match_loop_cpu_preset(vstore, engine):
    from valhelpers import tiny_model

    model = tiny_model(0, "cpu")
    rows, val = vstore.rows("train")[:4], vstore.rows("val")
    ref, _ = tracin_at_checkpoint(model, vstore, rows, val, "loop", progress=False)
    got, _ = tracin_at_checkpoint(model, vstore, rows, val, engine, batch_size=4, progress=False)
    assert rel_err(got, ref) <= AGREE_REL


@pytest.mark.parametrize("engine", ["jvp", "vmap"])
def test_fast_engines_match_loop_with_the_recipe_network_options(vstore, engine):
    # The demo's planner: normalised inputs, output units, and the plan and predictions anchored at
    # the present accelerations (data-only offsets, which forward-mode AD and vmap must pass through).
    from gradcurriculum.experiments.grid import LEARNING_RECIPE
    from gradcurriculum.planner.model import build_model

    options = {o.split("=")[0].removeprefix("planner_overrides."): o.split("=")[1]
               for o in LEARNING_RECIPE if o.startswith("planner_overrides.")}
    assert options["plan_anchor"] == "route"  # (its curvature loop steps through data only)
    kwargs = {k: (v == "true" if v in ("true", "false") else float(v) if k.endswith("scale") or k == "dropout" else v)
              for k, v in options.items()}
    if kwargs["prediction_anchor"] == "auto":  # as training resolves it for this store
        from gradcurriculum.planner.baselines import choose_prediction_anchor

        kwargs["prediction_anchor"] = choose_prediction_anchor(vstore, "train")[0]
    torch.manual_seed(0)
    model = build_model("tiny", **kwargs).eval()
    rows, val = vstore.rows("train")[:4], vstore.rows("val")
    ref, _ = tracin_at_checkpoint(model, vstore, rows, val, "loop", progress=False)
    got, _ = tracin_at_checkpoint(model, vstore, rows, val, engine, batch_size=4, progress=False)
    assert rel_err(got, ref) <= AGREE_REL


def test_head_subset_is_labelled_and_matches_loop(vstore, ckpts):
    a = score_tracin(vstore, ckpts[:1], engine="jvp", params="head", progress=False)
    b = score_tracin(vstore, ckpts[:1], engine="loop", params="head", progress=False)
    assert a.meta["method"] == "tracin-head" and "APPROXIMATION" in a.meta["params_note"]
    assert rel_err(a.frame["score"], b.frame["score"]) <= AGREE_REL


def test_multi_checkpoint_weighting(vstore, ckpts, loop_scores):
    single_b = score_tracin(vstore, ckpts[1:], engine="jvp", progress=False, weighting="uniform")
    single_a = score_tracin(vstore, ckpts[:1], engine="jvp", progress=False, weighting="uniform")
    cp = score_tracin(vstore, ckpts, engine="jvp", progress=False)  # lr weights 0.5, 0.25
    expected = 0.5 * single_a.frame["score"] + 0.25 * single_b.frame["score"]
    assert rel_err(cp.frame["score"], expected) <= 1e-5
    np.testing.assert_allclose(cp.frame["tracin_ckpt0"], single_a.frame["score"], rtol=1e-6)
    assert [c["weight"] for c in cp.meta["checkpoints"]] == [0.5, 0.25]
    uni = score_tracin(vstore, ckpts, engine="jvp", progress=False, weighting="uniform")
    assert rel_err(uni.frame["score"], single_a.frame["score"] + single_b.frame["score"]) <= 1e-5
    # Single checkpoint weighted by its lr = 0.5 x the unweighted score.
    assert rel_err(loop_scores.frame["score"], 0.5 * single_a.frame["score"]) <= AGREE_REL


def test_sign_duplicate_in_validation_is_top_proponent(vstore, ckpts):
    """Train row 3 is copied into the validation set: with it alone as g_val, its score is |g_3|^2 > 0."""
    t = score_tracin(vstore, ckpts[:1], engine="jvp", val_filter="scenario_id == 'dup'", weighting="uniform",
                     progress=False)
    s = t.frame["score"].to_numpy()
    assert s[3] > 0
    assert t.meta["num_val"] == 1 and t.meta["val_filter"] == "scenario_id == 'dup'"
    # Cosine similarity with g_val is 1 for the duplicate: the largest possible.
    from gradcurriculum.planner.model import forward_ad_safe
    from gradcurriculum.valuation.engines import mean_gradient
    from gradcurriculum.valuation.tracin import batches, planner_objective

    model = load_checkpoint(ckpts[0]).model
    with forward_ad_safe():
        obj = planner_objective(model)
        norms = []
        for r in vstore.rows("train"):
            g, _ = mean_gradient(obj, batches(vstore, np.array([r]), 1))
            norms.append(float(sum(v.double().square().sum() for v in g.values()) ** 0.5))
    cos = s / (np.array(norms) * norms[3])
    assert np.argmax(cos) == 3 and cos[3] == pytest.approx(1.0, rel=1e-4)
    assert s[3] == pytest.approx(norms[3] ** 2, rel=1e-4)


def test_sharded_merge_equals_unsharded(vstore, ckpts):
    full = score_tracin(vstore, ckpts[:1], engine="jvp", progress=False)
    shards = [score_tracin(vstore, ckpts[:1], engine="jvp", shard=(i, 3), progress=False) for i in (2, 0, 1)]
    assert sum(len(s) for s in shards) == len(full)
    merged = merge_shards(shards)
    assert list(merged.ids) == list(full.ids)
    np.testing.assert_allclose(merged.frame["score"], full.frame["score"], rtol=1e-6)
    np.testing.assert_allclose(merged.frame["score_norm"], full.frame["score_norm"], rtol=1e-6, atol=1e-9)
    assert merged.meta["merged_shards"] == 3 and "shard" not in merged.meta
    with pytest.raises(ScoreError, match="missing \\[1\\]"):
        merge_shards([shards[0], shards[1]])


def test_empty_validation_selection_is_an_error(vstore, ckpts):
    with pytest.raises(ScoreError, match="selects none"):
        score_tracin(vstore, ckpts[:1], val_filter="scenario_type == 'nope'", progress=False)
    with pytest.raises(ScoreError, match="not a valid pandas query"):
        score_tracin(vstore, ckpts[:1], val_filter="scenario_type ==", progress=False)


def test_checkpoint_not_matching_data_schema(tmp_path, vstore):
    from valhelpers import save_checkpoint

    from gradcurriculum.planner.model import build_model

    model = build_model("tiny", horizon=40)
    path = save_checkpoint(tmp_path / "h40.ckpt", model)
    with pytest.raises(SchemaMismatchError, match="horizon 40 steps vs 80"):
        score_tracin(vstore, [path], progress=False)


def test_captum_tracincp_agrees(tmp_path):
    """Our engines against captum's TracInCP on a small MLP with three checkpoints.

    captum is a test dependency: imported, not skipped, so the README's claim cannot pass unchecked.
    """
    import captum.influence as captum_influence
    from torch import nn
    from torch.utils.data import TensorDataset

    from gradcurriculum.valuation.engines import all_dots, mean_gradient, module_objective

    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(4, 8), nn.Tanh(), nn.Linear(8, 1))
    x, y = torch.randn(12, 4), torch.randn(12, 1)
    xv, yv = torch.randn(5, 4), torch.randn(5, 1)
    paths, lrs = [], [0.3, 0.2, 0.1]
    for k, lr in enumerate(lrs):
        with torch.no_grad():
            for p in model.parameters():
                p.add_(0.3 * torch.randn_like(p))
        paths.append(str(tmp_path / f"c{k}.pt"))
        torch.save({"state": model.state_dict(), "lr": lr}, paths[-1])

    def load(m, path):
        ck = torch.load(path, weights_only=True)
        m.load_state_dict(ck["state"])
        return ck["lr"]

    tracin = captum_influence.TracInCP(model, TensorDataset(x, y), paths, checkpoints_load_func=load,
                                       loss_fn=nn.MSELoss(reduction="none"), batch_size=1)
    expected = tracin.influence((xv, yv)).mean(0).double().numpy()  # (train,): mean over validation

    def loss(out, b):
        return (out - b["y"]).square().sum(-1)

    for engine in ("loop", "jvp", "vmap"):
        total = np.zeros(len(x))
        for path in paths:
            lr = load(model, path)
            obj = module_objective(model, loss, forward=lambda b: (b["x"],))
            g_val, _ = mean_gradient(obj, [{"x": xv[:3], "y": yv[:3]}, {"x": xv[3:], "y": yv[3:]}])
            total += lr * all_dots(obj, g_val, iter([{"x": x[:7], "y": y[:7]}, {"x": x[7:], "y": y[7:]}]), engine)
        assert rel_err(total, expected) <= AGREE_REL, engine
