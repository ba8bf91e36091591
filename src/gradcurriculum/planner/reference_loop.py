"""The release's per-agent-loop formulation of the same network, for benchmarks and one test.

Same modules, same weights, same math as ``GameFormer.forward``; only the batching differs:
the neighbour LSTM runs once per slot (20 calls) and each decoder level runs its
cross-attention block and Gaussian head once per decoded agent (11 calls per level), as
the public GameFormer-Planner code does. The level-k future encoding and agent
self-attention run once per level here (they do not depend on the agent). Do not train
with it: ``GameFormer.forward`` is the same function, faster.
"""

from __future__ import annotations

import torch

from gradcurriculum.planner.decoders import LevelOutput, prediction_anchor
from gradcurriculum.planner.model import GameFormer, PlannerOutput
from gradcurriculum.scenario.batch import ScenarioBatch


def _decode_per_agent(level, query: torch.Tensor, keys: torch.Tensor, key_valid: torch.Tensor,
                      anchor_xy: torch.Tensor) -> LevelOutput:
    """query (B, A, M, d); key_valid (B, Lk) shared or (B, A, Lk) per agent; anchor_xy (B, A, T, 2)."""
    contents, trajectories, scores = [], [], []
    for i in range(query.shape[1]):
        valid_i = key_valid if key_valid.dim() == 2 else key_valid[:, i]  # (B, Lk)
        content = level.cross(query[:, i], keys, valid_i)[:, None]  # (B, 1, M, d)
        trajectory, score = level.head(content, anchor_xy[:, i : i + 1])  # (B, 1, M, T, 4), (B, 1, M)
        contents.append(content)
        trajectories.append(trajectory)
        scores.append(score)
    return LevelOutput(torch.cat(contents, 1), torch.cat(trajectories, 1), torch.cat(scores, 1))


def forward_loop(model: GameFormer, batch: ScenarioBatch) -> PlannerOutput:
    """``model(batch)``, computed with Python loops over neighbour slots and decoded agents."""
    encoder, decoder = model.encoder, model.decoder
    ego, neighbors = encoder.agent_histories(batch)  # (B, Tp, 7), (B, N, Tp, 11)
    tokens = [encoder.ego_lstm(ego)] + [encoder.neighbor_lstm(neighbors[:, i]) for i in range(neighbors.shape[1])]
    scene = encoder.fuse(batch, torch.stack(tokens, dim=1), ego, neighbors)  # agent tokens (B, 1 + N, d)

    A = decoder.level0.num_agents
    origin = prediction_anchor(scene, A, model.config.horizon, model.config.prediction_anchor)  # (B, A, T, 2)
    levels = [_decode_per_agent(decoder.level0, decoder.level0.queries(scene), scene.tokens, scene.valid, origin)]
    for level in decoder.levels:
        previous = levels[-1]
        futures, interaction = level.interaction_tokens(scene, previous, decoder.future_encoder)
        keys, key_valid = level.keys(scene, interaction)  # (B, A + L, d), (B, A, A + L)
        levels.append(_decode_per_agent(level, previous.content + futures, keys, key_valid, origin))

    ego_content = levels[-1].content[:, 0]  # (B, M, d)
    plan, controls = model.planning_head(ego_content, scene.route_lanes, scene.route_valid, scene.ego_state)
    return PlannerOutput.from_levels(levels, plan, controls)
