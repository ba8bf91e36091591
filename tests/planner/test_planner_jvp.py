"""Forward-mode AD through the whole planner: jvp of the per-scenario losses = per-scenario g . v."""

from __future__ import annotations

import pytest
import torch
from torch.func import functional_call, jvp

from gradcurriculum.planner import build_model, forward_ad_safe, per_scenario_loss, scope_parameters
from gradcurriculum.planner.testing import random_batch


def backward_dots(model, batch, tangent: dict[str, torch.Tensor]) -> torch.Tensor:
    """The reference: one backward pass per scenario, then g_i . tangent."""
    dots = []
    for i in range(batch.batch_size):
        one = batch.select([i])
        model.zero_grad()
        per_scenario_loss(model(one), one).total.sum().backward()
        dots.append(sum((p.grad * tangent[n]).sum() for n, p in model.named_parameters() if n in tangent))
    return torch.stack(dots)


@pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated:DeprecationWarning")  # inside torch.func
@pytest.mark.parametrize("scope", ["all", "planning_head"])
def test_jvp_equals_backward_dot_products(scope):
    torch.manual_seed(0)
    model = build_model("tiny").eval()  # dropout off: scores must be deterministic
    batch = random_batch(4, seed=7)
    params = {n: p.detach() for n, p in scope_parameters(model, scope).items()}
    frozen = {n: p.detach() for n, p in model.named_parameters() if n not in params}
    buffers = dict(model.named_buffers())
    g = torch.Generator().manual_seed(1)
    tangent = {n: torch.randn(p.shape, generator=g) for n, p in params.items()}

    def losses(p):
        return per_scenario_loss(functional_call(model, (p, frozen, buffers), (batch,)), batch).total

    with forward_ad_safe():
        value, derivative = jvp(losses, (params,), (tangent,))
    with torch.no_grad():
        assert torch.allclose(value, per_scenario_loss(model(batch), batch).total, rtol=1e-5)
    reference = backward_dots(model, batch, tangent)
    torch.testing.assert_close(derivative, reference, rtol=1e-4, atol=1e-3)


def test_forward_ad_safe_restores_the_backend_flags():
    before = torch.backends.mkldnn.enabled, torch.backends.cudnn.enabled
    with forward_ad_safe():
        assert not torch.backends.mkldnn.enabled and not torch.backends.cudnn.enabled
    assert (torch.backends.mkldnn.enabled, torch.backends.cudnn.enabled) == before
