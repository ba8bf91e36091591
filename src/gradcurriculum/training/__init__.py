"""Training GameFormer with per-scenario weights: the recipe, checkpoints, resume, evaluation.

    from gradcurriculum.config import load_config
    from gradcurriculum.training import train, evaluate, load_planner, UniformWeighting

    cfg = load_config("paper", ["data=data/synth", "out=runs/x", "preset=cpu"])
    result = train(cfg, weighting=UniformWeighting("loss"))
    model, meta = load_planner(result.best_checkpoint)

``train`` and the Lightning module load on first use (PEP 562): valuation, the closed loop and
every pool or Ray worker that scores import ``training.checkpoint`` and ``training.evaluate``, and
Lightning is about 1.7 s of each worker's start.
"""

import importlib

from gradcurriculum.training.checkpoint import CheckpointError, list_epoch_checkpoints, load_planner, read_checkpoint
from gradcurriculum.training.evaluate import evaluate, evaluate_model
from gradcurriculum.training.weighting import TableWeighting, UniformWeighting, Weighting, weight_summary

_LAZY = {"NonFiniteLossError": "module", "RunDirError": "recipe", "RunResult": "recipe", "train": "recipe"}

__all__ = [
    "CheckpointError", "NonFiniteLossError", "RunDirError", "RunResult", "TableWeighting", "UniformWeighting",
    "Weighting", "evaluate", "evaluate_model", "list_epoch_checkpoints", "load_planner", "read_checkpoint",
    "train", "weight_summary",
]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
