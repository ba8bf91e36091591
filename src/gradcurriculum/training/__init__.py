"""Training GameFormer with per-scenario weights: the recipe, checkpoints, resume, evaluation.

    from gradcurriculum.config import load_config
    from gradcurriculum.training import train, evaluate, load_planner, UniformWeighting

    cfg = load_config("paper", ["data=data/synth", "out=runs/x", "preset=cpu"])
    result = train(cfg, weighting=UniformWeighting("loss"))
    model, meta = load_planner(result.best_checkpoint)

Attributes load their submodule on first use (PEP 562), so ``training.checkpoint`` and
``training.evaluate`` (what valuation, the closed loop and every Ray or pool worker that scores
need) do not import Lightning: that import is about 1.7 s of each worker's start.
"""

import importlib

_EXPORTS = {
    "CheckpointError": "checkpoint", "list_epoch_checkpoints": "checkpoint", "load_planner": "checkpoint",
    "read_checkpoint": "checkpoint", "evaluate": "evaluate", "evaluate_model": "evaluate",
    "NonFiniteLossError": "module", "RunDirError": "recipe", "RunResult": "recipe", "train": "recipe",
    "TableWeighting": "weighting", "UniformWeighting": "weighting", "Weighting": "weighting",
    "weight_summary": "weighting",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
