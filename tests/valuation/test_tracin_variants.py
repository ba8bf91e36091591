"""TracIn variants (dot, cosine, self) and loss terms (total, planning, prediction) against a hand loop.

The reference is independent of the engines: one ``torch.autograd.grad`` per scenario straight on
the model's parameters (no ``functional_call``, no vmap, no forward mode), flattened to float64,
with g_val the mean of the validation scenarios' gradients. Agreement to ``REL`` (max relative error).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from gradcurriculum.planner.losses import per_scenario_loss
from gradcurriculum.planner.model import scope_parameters
from gradcurriculum.valuation.checkpoints import load_checkpoint
from gradcurriculum.valuation.engines import all_dots, mean_gradient
from gradcurriculum.valuation.scores import read_scores
from gradcurriculum.valuation.tracin import batches, merge_shards, planner_objective, score_tracin

REL = 1e-5


def rel_err(a, b) -> float:
    return float(np.abs(np.asarray(a) - np.asarray(b)).max() / np.abs(np.asarray(b)).max())


def loss_term(terms, loss: str, out=None, b=None) -> torch.Tensor:
    """Written out from LossTerms' fields (and, for planning-l2, from the plan), not through tracin.LOSSES."""
    if loss == "planning-l2":
        diff = out.plan - b.ego_future  # (1, T, 3); yaw wrapped through atan2, not the package's wrap_angle
        yaw = torch.atan2(torch.sin(diff[..., 2]), torch.cos(diff[..., 2]))
        return 0.5 * (diff[..., 0] ** 2 + diff[..., 1] ** 2 + yaw**2).mean(-1) / 3
    if loss == "ego-prediction":  # the ego's best mode (smallest ADE) per level, its NLL / (A x T)
        total = 0.0
        for traj in out.trajectories:  # (1, A, M, T, 4)
            A, T = traj.shape[1], traj.shape[3]
            ego = traj[0, 0]  # (M, T, 4)
            err = (ego[..., :2].detach() - b.ego_future[0, None, :, :2]).norm(dim=-1).mean(-1)  # (M,)
            best = ego[int(err.argmin())]  # (T, 4)
            log_sigma = best[:, 2:].clamp(-2.0, 2.0)
            z = (b.ego_future[0, :, :2] - best[:, :2]) / log_sigma.exp()
            total = total + (log_sigma.sum() + 0.5 * z.square().sum()) / (A * T)
        return total[None]
    if loss == "total":
        return terms.total
    if loss == "planning":
        return terms.plan_trajectory + terms.plan_final
    return sum(terms.prediction_nll) + sum(terms.prediction_ce)


def hand_grads(model, store, rows, loss: str = "total", scope: str = "all") -> np.ndarray:
    """(N, P) float64: each row's gradient, one reverse pass per scenario."""
    params = list(scope_parameters(model, scope).values())
    out = []
    for r in rows:
        b = store.batch(np.array([r]))
        out_b = model(b)
        value = loss_term(per_scenario_loss(out_b, b), loss, out_b, b).sum()
        g = torch.autograd.grad(value, params, allow_unused=True)
        out.append(np.concatenate([(torch.zeros_like(p) if x is None else x).double().flatten().numpy()
                                   for p, x in zip(params, g, strict=True)]))
    return np.stack(out)


@pytest.fixture(scope="module")
def hand(vstore, ckpts):
    """Per-loss (train gradients (N, P), g_val (P,)) under checkpoint a."""
    model = load_checkpoint(ckpts[0]).model
    cache = {}

    def get(loss: str = "total", scope: str = "all", which: int = 0):
        key = (loss, scope, which)
        if key not in cache:
            m = model if which == 0 else load_checkpoint(ckpts[which]).model
            g = hand_grads(m, vstore, vstore.rows("train"), loss, scope)
            gv = hand_grads(m, vstore, vstore.rows("val"), loss, scope).mean(0)
            cache[key] = g, gv
        return cache[key]

    return get


def expected(g: np.ndarray, gv: np.ndarray, variant: str) -> np.ndarray:
    if variant == "dot":
        return g @ gv
    if variant == "self":
        return (g * g).sum(1)
    return (g @ gv) / (np.linalg.norm(g, axis=1) * np.linalg.norm(gv))


@pytest.mark.parametrize("engine", ["vmap", "loop"])
@pytest.mark.parametrize("variant", ["cosine", "self"])
def test_norm_variants_match_hand_loop(vstore, ckpts, hand, variant, engine):
    g, gv = hand("total")
    t = score_tracin(vstore, ckpts[:1], engine=engine, variant=variant, weighting="uniform", batch_size=4,
                     progress=False)
    assert rel_err(t.frame["score"], expected(g, gv, variant)) <= REL
    assert rel_err(t.frame["grad_norm"], np.linalg.norm(g, axis=1)) <= REL
    assert t.meta["variant"] == variant and t.meta["engine"] == engine and t.meta["method"] == f"tracin-{variant}"
    if variant == "cosine":
        assert np.all(np.abs(t.frame["score"]) <= 1 + 1e-6)


@pytest.mark.parametrize(("variant", "engine"), [("dot", "jvp"), ("cosine", "vmap"), ("self", "loop")])
@pytest.mark.parametrize("loss", ["planning", "prediction", "planning-l2", "ego-prediction"])
def test_loss_terms_match_hand_loop(vstore, ckpts, hand, loss, variant, engine):
    g, gv = hand(loss)
    t = score_tracin(vstore, ckpts[:1], engine=engine, variant=variant, loss=loss, weighting="uniform",
                     batch_size=4, progress=False)
    assert rel_err(t.frame["score"], expected(g, gv, variant)) <= REL
    assert t.meta["loss"] == loss and t.meta["method"] == f"tracin-{variant}-{loss}".replace("-dot", "")


def test_loss_terms_differ_and_head_planning_matches(vstore, ckpts, hand):
    """The three objectives give different scores; params=head with loss=planning equals the head reference."""
    by_loss = {loss: score_tracin(vstore, ckpts[:1], loss=loss, weighting="uniform", progress=False)
               for loss in ("total", "planning", "prediction")}
    s = {k: v.frame["score"].to_numpy() for k, v in by_loss.items()}
    assert rel_err(s["planning"], s["total"]) > 1e-3 and rel_err(s["prediction"], s["total"]) > 1e-3
    g, gv = hand("planning", "planning_head")
    t = score_tracin(vstore, ckpts[:1], params="head", loss="planning", variant="cosine", weighting="uniform",
                     progress=False)
    assert rel_err(t.frame["score"], expected(g, gv, "cosine")) <= REL
    assert t.meta["method"] == "tracin-cosine-planning-head"


def test_dot_default_is_todays_score(vstore, ckpts, hand):
    """Defaults (dot, total, auto -> jvp) give exactly the numbers of the pre-variant code path."""
    from gradcurriculum.planner.model import forward_ad_safe

    default = score_tracin(vstore, ckpts, progress=False)
    explicit = score_tracin(vstore, ckpts, engine="jvp", variant="dot", loss="total", progress=False)
    assert np.array_equal(default.frame["score"], explicit.frame["score"])
    # The pre-variant code: lr-weighted sum over checkpoints of all_dots(planner_objective(model), g_val) on jvp.
    total = 0.0
    for path in ckpts:
        ck = load_checkpoint(path)
        with forward_ad_safe():
            obj = planner_objective(ck.model)
            g_val, _ = mean_gradient(obj, batches(vstore, vstore.rows("val"), 16))
            total = total + ck.lr * all_dots(obj, g_val, batches(vstore, vstore.rows("train"), 16), "jvp")
    assert np.array_equal(default.frame["score"].to_numpy(), total)
    assert default.meta["method"] == "tracin" and default.meta["engine"] == "jvp"
    assert (default.meta["variant"], default.meta["loss"]) == ("dot", "total")
    assert "grad_norm" not in default.frame
    g, gv = hand("total")
    single = score_tracin(vstore, ckpts[:1], weighting="uniform", progress=False)
    assert rel_err(single.frame["score"], expected(g, gv, "dot")) <= REL


def test_jvp_refused_and_auto_switches(vstore, ckpts):
    for variant in ("cosine", "self"):
        with pytest.raises(ValueError, match="needs every scenario's gradient norm.*'jvp'"):
            score_tracin(vstore, ckpts[:1], engine="jvp", variant=variant, progress=False)
        t = score_tracin(vstore, ckpts[:1], variant=variant, progress=False)
        assert (t.meta["engine"], t.meta["engine_requested"]) == ("vmap", "auto")


def test_bad_choices_are_refused(vstore, ckpts):
    with pytest.raises(KeyError, match="unknown TracIn variant"):
        score_tracin(vstore, ckpts[:1], variant="relatif", progress=False)
    with pytest.raises(KeyError, match="unknown TracIn loss"):
        score_tracin(vstore, ckpts[:1], loss="plan", progress=False)
    for loss in ("prediction", "ego-prediction"):
        with pytest.raises(ValueError, match="every gradient would be 0"):
            score_tracin(vstore, ckpts[:1], params="head", loss=loss, progress=False)
    with pytest.raises(ValueError, match="never looks at the validation set"):
        score_tracin(vstore, ckpts[:1], variant="self", val_filter="scenario_id == 'dup'", progress=False)


def test_metadata_checkpoints_and_weighting(vstore, ckpts, hand):
    """Two checkpoints: lr weights 0.5 and 0.25 over the hand self-influence; path, epoch recorded per checkpoint."""
    t = score_tracin(vstore, ckpts, variant="self", loss="planning", progress=False)
    ga, _ = hand("planning", which=0)
    gb, _ = hand("planning", which=1)
    assert rel_err(t.frame["score"], 0.5 * (ga * ga).sum(1) + 0.25 * (gb * gb).sum(1)) <= REL
    assert rel_err(t.frame["grad_norm_ckpt1"], np.linalg.norm(gb, axis=1)) <= REL
    m = t.meta
    assert [c["path"] for c in m["checkpoints"]] == [str(p) for p in ckpts]
    assert [c["epoch"] for c in m["checkpoints"]] == [1, 1] and [c["weight"] for c in m["checkpoints"]] == [0.5, 0.25]
    assert all(c["g_val_norm"] is None and len(c["sha256"]) == 64 for c in m["checkpoints"])
    assert m["num_val"] is None and "never looks at g_val" in m["direction"]
    assert m["method"] == "tracin-self-planning"


def test_cosine_shards_merge(vstore, ckpts):
    full = score_tracin(vstore, ckpts[:1], variant="cosine", progress=False)
    shards = [score_tracin(vstore, ckpts[:1], variant="cosine", shard=(i, 2), progress=False) for i in (1, 0)]
    merged = merge_shards(shards)
    np.testing.assert_allclose(merged.frame["score"], full.frame["score"], rtol=1e-6)
    np.testing.assert_allclose(merged.frame["grad_norm"], full.frame["grad_norm"], rtol=1e-6)
    other = score_tracin(vstore, ckpts[:1], variant="cosine", loss="planning", shard=(1, 2), progress=False)
    with pytest.raises(ValueError, match="disagree on 'method'"):
        merge_shards([shards[1], other])


def test_cli_flags_end_to_end(tmp_path, vstore, ckpts, hand):
    from gradcurriculum.cli import app

    runner = CliRunner()
    out = tmp_path / "cos.parquet"
    res = runner.invoke(app, ["score", "tracin", "--data", str(vstore.root), "--ckpt", str(ckpts[0]), "--out",
                              str(out), "--variant", "cosine", "--loss", "planning", "--weighting", "uniform",
                              "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "vmap engine" in res.output and "tracin-cosine-planning" in res.output
    t = read_scores(out)
    assert (t.meta["variant"], t.meta["loss"], t.meta["engine"]) == ("cosine", "planning", "vmap")
    g, gv = hand("planning")
    assert rel_err(t.frame["score"], expected(g, gv, "cosine")) <= REL
    res = runner.invoke(app, ["score", "tracin", "--data", str(vstore.root), "--ckpt", str(ckpts[0]), "--out",
                              str(tmp_path / "x.parquet"), "--variant", "self", "--engine", "jvp", "--no-progress"])
    assert res.exit_code == 2 and "error:" in res.output and "gradient norm" in res.output
    assert not (tmp_path / "x.parquet").exists()
    res = runner.invoke(app, ["score", "tracin", "--data", str(vstore.root), "--ckpt", str(ckpts[0]), "--out",
                              str(tmp_path / "x.parquet"), "--loss", "everything", "--no-progress"])
    assert res.exit_code == 2 and "unknown TracIn loss" in res.output
