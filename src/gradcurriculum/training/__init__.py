"""Training GameFormer with per-scenario weights: the recipe, checkpoints, resume, evaluation.

    from gradcurriculum.config import load_config
    from gradcurriculum.training import train, evaluate, load_planner, UniformWeighting

    cfg = load_config("paper", ["data=data/synth", "out=runs/x", "preset=cpu"])
    result = train(cfg, weighting=UniformWeighting("loss"))
    model, meta = load_planner(result.best_checkpoint)
"""

from gradcurriculum.training.checkpoint import CheckpointError, list_epoch_checkpoints, load_planner, read_checkpoint
from gradcurriculum.training.evaluate import evaluate, evaluate_model
from gradcurriculum.training.module import NonFiniteLossError
from gradcurriculum.training.recipe import RunDirError, RunResult, train
from gradcurriculum.training.weighting import TableWeighting, UniformWeighting, Weighting, weight_summary

__all__ = [
    "CheckpointError", "NonFiniteLossError", "RunDirError", "RunResult", "TableWeighting", "UniformWeighting",
    "Weighting", "evaluate", "evaluate_model", "list_epoch_checkpoints", "load_planner", "read_checkpoint",
    "train", "weight_summary",
]
