"""The planner's hand-written blocks against the plain formulas (or torch's modules) they rewrite for speed."""

from __future__ import annotations

import pytest
import torch
import torch.autograd.forward_ad as fwAD
from torch import nn
from torch.func import functional_call

from gradcurriculum.planner.config import get_preset
from gradcurriculum.planner.decoders import FutureEncoder
from gradcurriculum.planner.encoders import PolylineEncoder
from gradcurriculum.planner.layers import MultiHeadAttention
from gradcurriculum.scenario.contract import DT_S


def test_attention_equals_torch_multihead_attention_with_masks():
    torch.manual_seed(0)
    d, heads, B, Lq, Lk = 16, 4, 3, 5, 7
    ours = MultiHeadAttention(d, heads, dropout=0.0)
    ref = nn.MultiheadAttention(d, heads, batch_first=True)
    ref.load_state_dict(ours.state_dict())  # the same parameter layout
    q, kv = torch.randn(B, Lq, d), torch.randn(B, Lk, d)
    valid = torch.rand(B, Lq, Lk) > 0.4
    valid[..., 0] = True  # every query sees a key
    out = ours(q, kv, valid)
    # torch's attn_mask: True = not allowed, one (Lq, Lk) mask per batch and head
    expected, _ = ref(q, kv, kv, attn_mask=(~valid).repeat_interleave(heads, dim=0), need_weights=False)
    torch.testing.assert_close(out, expected, rtol=1e-5, atol=1e-5)
    key_valid = valid[:, 0]  # (B, Lk) one mask for all queries
    expected, _ = ref(q, kv, kv, key_padding_mask=~key_valid, need_weights=False)
    torch.testing.assert_close(ours(q, kv, key_valid), expected, rtol=1e-5, atol=1e-5)


def plain_future_encoding(enc: FutureEncoder, xy: torch.Tensor, origin: torch.Tensor, params=None) -> torch.Tensor:
    """The definition: per-step features -> MLP -> max over the 80 steps."""
    B, A, M, T, _ = xy.shape
    start = origin[:, :, None, None, :].expand(B, A, M, 1, 2)
    step = torch.diff(torch.cat([start, xy], dim=-2), dim=-2)
    features = torch.cat([xy, torch.atan2(step[..., 1], step[..., 0])[..., None], step / DT_S], dim=-1)
    mlp = enc.mlp if params is None else (lambda x: functional_call(enc.mlp, params, (x,)))
    return mlp(features).max(dim=-2).values


@pytest.mark.parametrize("future_hidden", [16, 48])  # winning-step rows (16 < 80 / 2) | plain max (48)
def test_future_encoder_equals_mlp_then_max_in_value_gradient_and_tangent(future_hidden):
    torch.manual_seed(0)
    enc = FutureEncoder(get_preset("tiny", future_hidden=future_hidden))
    xy, origin = torch.randn(2, 3, 4, 80, 2) * 20, torch.randn(2, 3, 2) * 5
    out, ref = enc(xy, origin), plain_future_encoding(enc, xy, origin)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)

    params = dict(enc.named_parameters())
    weights = torch.randn_like(out)
    g = torch.autograd.grad((out * weights).sum(), list(params.values()))
    g_ref = torch.autograd.grad((ref * weights).sum(), list(params.values()))
    for a, b in zip(g, g_ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)

    tangent = {k: torch.randn_like(p) for k, p in params.items()}
    with torch.no_grad(), fwAD.dual_level():
        dual = {k: fwAD.make_dual(p.detach(), tangent[k]) for k, p in params.items()}
        t = fwAD.unpack_dual(functional_call(enc, dual, (xy, origin))).tangent
        mlp_dual = {k.removeprefix("mlp."): v for k, v in dual.items()}
        t_ref = fwAD.unpack_dual(plain_future_encoding(enc, xy, origin, mlp_dual)).tangent
    torch.testing.assert_close(t, t_ref, rtol=1e-5, atol=1e-4)


def test_polyline_encoder_equals_point_mlp_plus_position_then_max():
    torch.manual_seed(0)
    cfg = get_preset("tiny")
    enc = PolylineEncoder(("x", "y", "heading"), 20, cfg).eval()
    points, valid = torch.randn(2, 4, 20, 3), torch.rand(2, 4, 20) > 0.2
    tokens, token_valid = enc(points, valid)
    h = enc.point_mlp(torch.where(valid[..., None], points, 0.0)) + enc.position  # (2, 4, 20, d)
    expected = h.view(2, 4, 2, 10, -1).amax(dim=3).reshape(2, 8, -1)
    torch.testing.assert_close(tokens, expected, rtol=1e-5, atol=1e-5)
    assert token_valid.tolist() == valid.view(2, 4, 2, 10).all(-1).reshape(2, 8).tolist()
