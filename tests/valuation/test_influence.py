"""LiSSA on quadratics with a known Hessian: convergence to the exact iHVP, and the disagreement diagnostic."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from gradcurriculum.valuation.engines import all_dots, module_objective
from gradcurriculum.valuation.influence import LissaConfig, lissa, lissa_diagnostic


class Theta(nn.Module):
    def __init__(self, d: int):
        super().__init__()
        self.theta = nn.Parameter(torch.zeros(d, dtype=torch.float64))

    def forward(self, batch):
        return self.theta


def quadratic_objective(d: int):
    """l_i(theta) = 0.5 (theta - c_i)^T A_i (theta - c_i): the Hessian of example i is A_i."""
    model = Theta(d)

    def loss(theta, b):
        r = theta - b["c"]  # (B, d)
        return 0.5 * torch.einsum("bi,bij,bj->b", r, b["A"], r)

    return module_objective(model, loss)


def spd(rng, d, lo, hi):
    q, _ = np.linalg.qr(rng.normal(size=(d, d)))
    return q @ np.diag(np.linspace(lo, hi, d)) @ q.T


@pytest.mark.parametrize("hvp", ["fwd-rev", "rev-rev"])
def test_lissa_converges_to_exact_ihvp(hvp):
    rng = np.random.default_rng(0)
    d = 5
    A = spd(rng, d, 0.5, 4.0)
    n = 16
    As = torch.tensor(np.stack([A] * n))
    cs = torch.tensor(rng.normal(size=(n, d)))
    obj = quadratic_objective(d)
    v = {"theta": torch.tensor(rng.normal(size=d))}
    cfg = LissaConfig(depth=400, damping=0.001, scale=10.0, repetitions=3, batch_size=4, hvp=hvp)

    def sample(g):
        i = g.choice(n, 4, replace=False)
        return {"A": As[i], "c": cs[i]}

    res = lissa(obj, v, sample, cfg, progress=False)
    exact = np.linalg.solve(A + cfg.damping * cfg.scale * np.eye(d), v["theta"].numpy())
    np.testing.assert_allclose(res.ihvp["theta"].numpy(), exact, rtol=1e-6)
    assert res.diagnostic["agree"] is True and res.diagnostic["energy_share"] == pytest.approx(1.0, abs=1e-9)
    # influence = g_i . H^-1 v by the jvp engine equals the closed form A (theta - c_i) . x
    theta = obj.params["theta"].numpy()
    batch = {"A": As, "c": cs}
    got = all_dots(obj, res.ihvp, iter([batch]), "jvp")
    np.testing.assert_allclose(got, (theta - cs.numpy()) @ A @ res.ihvp["theta"].numpy(), rtol=1e-9)


def test_diagnostic_flags_disagreeing_repetitions():
    """Per-example Hessians of random sign and large spread, one example per step, few steps: noisy estimates."""
    rng = np.random.default_rng(1)
    d, n = 20, 64
    As = torch.tensor(np.stack([(m + m.T) * 3 for m in rng.normal(size=(n, d, d))]))
    obj = quadratic_objective(d)
    v = {"theta": torch.tensor(rng.normal(size=d))}
    cfg = LissaConfig(depth=30, damping=0.0, scale=2.0, repetitions=3, batch_size=1)
    with pytest.warns(UserWarning, match="disagree"):
        res = lissa(obj, v, lambda g: {"A": As[g.integers(n, size=1)], "c": torch.zeros(1, d)}, cfg,
                    progress=False)
    diag = res.diagnostic
    assert diag["agree"] is False and diag["min_cosine"] < 0.5 and diag["energy_share"] < 0.9
    assert len(diag["pairwise_cosine"]) == 3


def test_diagnostic_values():
    e = [np.array([1.0, 0.0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0])]
    diag = lissa_diagnostic(e)
    assert diag["pairwise_cosine"] == {"0,1": 0.0, "0,2": -1.0, "1,2": 0.0}
    assert diag["energy_share"] == pytest.approx((1 / 9) / 1.0)  # |mean|^2 = 1/9, mean |h|^2 = 1


@pytest.mark.filterwarnings("ignore:LiSSA repetitions disagree")
def test_planner_influence_runs_and_records_diagnostic(vstore, ckpts):
    from gradcurriculum.valuation.influence import score_influence

    cfg = LissaConfig(depth=3, damping=0.1, scale=1e9, repetitions=2, batch_size=2)
    t = score_influence(vstore, ckpts[0], cfg, params="head", progress=False)  # may warn: 3 steps disagree
    assert t.meta["method"] == "influence-lissa-head" and len(t) == 8
    assert set(t.meta["lissa_diagnostic"]) >= {"pairwise_cosine", "energy_share", "agree"}
    assert np.isfinite(t.frame["score"]).all()



@pytest.mark.filterwarnings("ignore:LiSSA repetitions disagree")
def test_lissa_repetitions_as_tasks_give_the_same_scores(vstore, ckpts):
    """--workers 2: LiSSA's repetitions run as task-map jobs in worker processes; the scores and the
    diagnostic equal the one-process run's exactly (each repetition draws from its own seeded rng)."""
    from gradcurriculum.valuation.influence import score_influence

    cfg = LissaConfig(depth=4, damping=0.1, scale=1e9, repetitions=3, batch_size=2)
    # batch_size 2: the 8 training rows make 4 batches, so the dot pass runs as 2 blocks of 2 batches
    one = score_influence(vstore, ckpts[0], cfg, progress=False, device="cpu", batch_size=2)
    pooled = score_influence(vstore, ckpts[0], cfg, progress=False, device="cpu", workers=2, threads=1, batch_size=2)
    np.testing.assert_array_equal(one.frame["score"].to_numpy(), pooled.frame["score"].to_numpy())
    assert one.meta["lissa_diagnostic"] == pooled.meta["lissa_diagnostic"]


def test_influence_dot_pass_in_blocks_equals_one_pass(vstore, ckpts):
    """The dot pass as 3 pool tasks over blocks of whole batches (8 rows, batch 2: blocks of 2, 1
    and 1 batches) gives every row's g_i . v in row order, bit for bit the one-pass dots; a block
    count above the number of batches is capped (no empty block)."""
    from gradcurriculum.planner.model import forward_ad_safe
    from gradcurriculum.valuation.checkpoints import load_checkpoint
    from gradcurriculum.valuation.influence import _sharded_dots
    from gradcurriculum.valuation.tracin import batches, planner_objective

    model = load_checkpoint(ckpts[0], vstore).model.eval()
    rows = vstore.rows("train")
    gen = torch.Generator().manual_seed(0)
    v = {k: torch.randn(p.shape, generator=gen) for k, p in model.named_parameters()}
    with forward_ad_safe():  # the LSTM's forward-mode AD (the engines' own setting)
        expected = all_dots(planner_objective(model, "all"), v, batches(vstore, rows, 2), "jvp")
    opts = dict(engine="jvp", params="all", precision="fp32", batch_size=2, progress=False)
    for workers in (3, 9):
        got = _sharded_dots(model, vstore, rows, v, workers, "local", None, 1, torch.device("cpu"), **opts)
        assert got.shape == (len(rows),)
        np.testing.assert_array_equal(got, expected)
