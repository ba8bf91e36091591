"""The LightningModule that trains GameFormer with per-scenario weights, and the epoch recorder.

Lightning owns the loop, accumulation, mixed precision, clipping, DDP and logging; this
module adds what the method needs on top:

- the weighted batch loss ``(1/|B|) sum_i w_i l_i`` (``loss`` mechanism; weights looked up
  by ``batch.index`` in a per-epoch tensor aligned to store rows) or the plain mean
  (``sampling`` mechanism, where the sampler already drew scenarios ~ w);
- NaN/inf-loss protection: the step is skipped on every rank and counted; past
  ``max_nonfinite_steps`` the run fails with ``NonFiniteLossError``;
- per-epoch torch seeding by (seed, epoch, rank), so dropout of a resumed epoch replays;
- ``EpochRecorder``: at the end of every epoch one metrics.jsonl line, ``epoch=EE.ckpt``
  (with the epoch's learning rate) and ``best.ckpt`` (lowest validation loss).
"""

from __future__ import annotations

import bisect
import dataclasses
import json
import math
import time
from pathlib import Path

import lightning as L
import numpy as np
import torch

from gradcurriculum.config import TrainConfig, config_to_dict
from gradcurriculum.planner.config import PlannerConfig
from gradcurriculum.planner.losses import per_scenario_loss
from gradcurriculum.planner.metrics import per_scenario_metrics
from gradcurriculum.planner.model import build_model
from gradcurriculum.scenario.store import ScenarioDataset, ScenarioStore
from gradcurriculum.training.checkpoint import (
    CKPT_FORMAT,
    CKPT_VERSION,
    META_KEY,
    atomic_replace,
    epoch_checkpoint_name,
    has_training_state,
    list_epoch_checkpoints,
    write_weights_only,
)
from gradcurriculum.training.data import EpochSampler, EpochWeights, eval_loader, torch_seed, train_loader
from gradcurriculum.training.evaluate import MetricSums
from gradcurriculum.training.weighting import weight_summary


class NonFiniteLossError(RuntimeError):
    """Too many training steps had a NaN or inf loss."""


def lr_factor(cfg: TrainConfig, epochs_done: int) -> float:
    """LR multiplier for the epoch after ``epochs_done`` completed epochs (0-based epoch index)."""
    if cfg.lr_schedule == "step":  # paper: x gamma every lr_step_epochs epochs
        return cfg.lr_gamma ** (epochs_done // cfg.lr_step_epochs)
    if cfg.lr_schedule == "multistep":  # release: x gamma at each milestone (as MultiStepLR)
        return cfg.lr_gamma ** bisect.bisect_right(sorted(cfg.lr_milestones), epochs_done)
    return 1.0


def cosine_factor(cfg: TrainConfig, step: int, total_steps: int) -> float:
    """LR multiplier at optimizer step ``step`` (0-based): linear warm-up, then cosine to ``min_lr_ratio``."""
    if step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    progress = min(1.0, (step - cfg.warmup_steps) / max(1, total_steps - cfg.warmup_steps))
    return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


def json_safe(row: dict) -> dict:
    """NaN / inf become null, so every metrics.jsonl line is strict JSON."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in row.items()}


class PlannerModule(L.LightningModule):
    def __init__(self, cfg: TrainConfig, planner_config: PlannerConfig, store: ScenarioStore,
                 epoch_weights: EpochWeights, data_hash: str):
        super().__init__()
        self.cfg = cfg
        self.planner_config = planner_config
        self.store = store
        self.epoch_weights = epoch_weights
        self.data_hash = data_hash
        self.mechanism = epoch_weights.weighting.mechanism
        self.model = build_model(planner_config)  # initialised from the global seed set by the recipe
        self.train_set = ScenarioDataset(store, cfg.train_split, rows=epoch_weights.rows)
        epoch_weights.current_losses = self.current_losses
        self.val_set = ScenarioDataset(store, cfg.val_split)
        self.register_buffer("row_weights", torch.ones(len(store)), persistent=False)
        # Run state that survives a resume (saved in on_save_checkpoint).
        self.nonfinite_steps = 0
        self.best_val_loss = math.inf
        self.best_epoch = 0
        # Per-epoch state.
        self.epoch_lr = cfg.lr
        self.epoch_started = time.time()
        self.weights_summary: dict[str, float] = {}
        self.train_sums = torch.zeros(3, dtype=torch.float64)  # unweighted loss sum, weighted sum, count
        self.val_result: dict[str, float] = {}

    @property
    def epoch(self) -> int:
        """The current epoch, counted from 1."""
        return self.current_epoch + 1

    # --- data
    def train_dataloader(self):
        sampler = EpochSampler(len(self.train_set), self.cfg.seed, self.mechanism, self.epoch_weights,
                               current_epoch=lambda: self.trainer.fit_loop.epoch_progress.current.processed + 1,
                               rank=self.global_rank, world_size=self.trainer.world_size)
        return train_loader(self.train_set, sampler, self.cfg.batch_size, self.cfg.num_workers, self.cfg.seed)

    def val_dataloader(self):
        return eval_loader(self.val_set, self.cfg.batch_size, self.cfg.num_workers,
                           self.global_rank, self.trainer.world_size)

    @torch.no_grad()
    def current_losses(self, rows: np.ndarray) -> np.ndarray:
        """Per-scenario losses of store ``rows`` under the current weights (eval mode; for SPL)."""
        was_training = self.model.training
        self.model.eval()
        out = [per_scenario_loss(self.model(b.to(self.device)), b.to(self.device)).total.double().cpu()
               for b in self.store.iter_batches(rows, 4 * self.cfg.batch_size)]
        self.model.train(was_training)
        return torch.cat(out).numpy()

    # --- optimisation
    def configure_optimizers(self):
        params = list(self.model.parameters())
        # The fused kernel exists for CPU and CUDA tensors; the for-loop default costs a tenth of a
        # tiny-preset CPU step (22 ms of about 200; fused: 3 ms). Lightning cannot clip the gradients
        # of a fused optimizer under mixed precision (it unscales inside), so those runs keep the loop.
        fused = (self.cfg.fused_optimizer and self.cfg.precision == "32-true"
                 and all(p.device.type in ("cpu", "cuda") for p in params))
        opt = torch.optim.AdamW(params, lr=self.cfg.lr, weight_decay=self.cfg.weight_decay, fused=fused or None)
        # LambdaLR's state_dict holds only plain numbers (a lambda is not saved), so checkpoints
        # stay weights_only-loadable; MultiStepLR would pickle a Counter.
        cfg = self.cfg
        if cfg.lr_schedule == "cosine":
            total = int(self.trainer.estimated_stepping_batches)
            sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: cosine_factor(cfg, s, total))
            return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda e: lr_factor(cfg, e))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "epoch"}}

    def on_train_epoch_start(self) -> None:
        torch.manual_seed(torch_seed(self.cfg.seed, self.epoch, self.global_rank))
        w_rows = self.epoch_weights.row_weights(self.epoch)
        self.weights_summary = weight_summary(self.epoch_weights.split_weights(self.epoch))
        self.row_weights = torch.as_tensor(w_rows, dtype=torch.float32, device=self.device)
        self.epoch_lr = float(self.trainer.optimizers[0].param_groups[0]["lr"])
        self.epoch_started = time.time()
        self.train_sums = torch.zeros(3, dtype=torch.float64)

    def training_step(self, batch, batch_idx):
        output = self.model(batch)
        terms = per_scenario_loss(output, batch)
        per_scenario = terms.total  # (B,)
        if self.cfg.plan_loss_weight != 1.0:
            per_scenario = per_scenario + (self.cfg.plan_loss_weight - 1.0) * terms.planning
        if self.mechanism == "loss":
            w = self.row_weights[batch.index]  # (B,)
            loss = (w * per_scenario).mean()  # Algorithm 1: (1/|B|) sum_i w_i l_i
        else:
            loss = per_scenario.mean()
        bad = not bool(torch.isfinite(loss))
        if self.trainer.world_size > 1:  # every rank must skip together, or DDP deadlocks
            bad = self.trainer.strategy.reduce_boolean_decision(bad, all=False)
        if bad:
            self.nonfinite_steps += 1
            if self.nonfinite_steps > self.cfg.max_nonfinite_steps:
                raise NonFiniteLossError(
                    f"{self.nonfinite_steps} training steps had a NaN/inf loss (max_nonfinite_steps="
                    f"{self.cfg.max_nonfinite_steps}); last at epoch {self.epoch}, batch {batch_idx}. "
                    "Lower lr, check the data, or use precision=32-true."
                )
            return None  # Lightning skips backward and the optimizer update
        d = per_scenario.detach().double().cpu()
        weighted_sum = loss.detach().double().cpu() * len(d)  # sum_i w_i l_i (loss mechanism) or sum_i l_i
        self.train_sums += torch.stack([d.sum(), weighted_sum, torch.tensor(float(len(d)), dtype=torch.float64)])
        self.log("train/loss", loss.detach(), on_step=True, on_epoch=False, prog_bar=True, batch_size=len(d))
        return loss

    # --- validation
    def on_validation_epoch_start(self) -> None:
        self._val_sums = MetricSums()

    def validation_step(self, batch, batch_idx):
        output = self.model(batch)
        terms = per_scenario_loss(output, batch)
        self._val_sums.update(terms.total, terms.planning, per_scenario_metrics(output, batch))

    def on_validation_epoch_end(self) -> None:
        sums = self._val_sums
        if self.trainer.world_size > 1:
            sums.values = self.trainer.strategy.reduce(sums.values.to(self.device), reduce_op="sum").cpu().double()
        self.val_result = sums.result()
        if not self.trainer.sanity_checking:
            self.log_dict({f"val/{k}": float(v) for k, v in self.val_result.items() if k != "num_scenarios"},
                          rank_zero_only=True)

    # --- run state in checkpoints
    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint[META_KEY] = {
            "format": CKPT_FORMAT, "version": CKPT_VERSION,
            "epoch": self.epoch, "lr": self.epoch_lr,
            "preset": self.cfg.preset, "planner_config": dataclasses.asdict(self.planner_config),
            "train_config": config_to_dict(self.cfg), "data_hash": self.data_hash,
            "mechanism": self.mechanism, "weighting": repr(self.epoch_weights.weighting),
            "val_loss": self.val_result.get("loss", float("nan")),
            "nonfinite_steps": self.nonfinite_steps,
            "best_val_loss": self.best_val_loss, "best_epoch": self.best_epoch,
        }

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        meta = checkpoint[META_KEY]
        self.nonfinite_steps = int(meta["nonfinite_steps"])
        self.best_val_loss = float(meta["best_val_loss"])
        self.best_epoch = int(meta["best_epoch"])


class EpochRecorder(L.Callback):
    """End of every epoch: a metrics.jsonl line, ``checkpoints/epoch=EE.ckpt``, ``best.ckpt``.

    Order matters for resume: the metrics line is written first and the checkpoint second;
    a resume drops metrics lines newer than its checkpoint, so a kill between the two only
    repeats that epoch.
    """

    def __init__(self, run_dir: Path):
        self.run_dir = Path(run_dir)
        self.ckpt_dir = self.run_dir / "checkpoints"
        self.rows: list[dict] = []

    def on_train_epoch_end(self, trainer: L.Trainer, module: PlannerModule) -> None:
        sums = module.train_sums.to(module.device)
        if trainer.world_size > 1:
            sums = trainer.strategy.reduce(sums, reduce_op="sum")
        loss_sum, obj_sum, count = (float(x) for x in sums.cpu())
        val = module.val_result
        val_loss = val.get("loss", float("nan"))
        improved = math.isfinite(val_loss) and val_loss < module.best_val_loss
        if improved:
            module.best_val_loss, module.best_epoch = val_loss, module.epoch
        row = {
            "epoch": module.epoch, "lr": module.epoch_lr,
            "train_loss": loss_sum / count if count else float("nan"),
            "train_objective": obj_sum / count if count else float("nan"),
            "val_loss": val_loss,
            **{f"val_{k}": v for k, v in val.items() if k != "loss"},
            "mechanism": module.mechanism, **module.weights_summary,
            "nonfinite_steps": module.nonfinite_steps,
            "best_epoch": module.best_epoch, "best_val_loss": module.best_val_loss,
            "wall_s": time.time() - module.epoch_started,
        }
        self.rows.append(row)
        if trainer.is_global_zero:
            with open(self.run_dir / "metrics.jsonl", "a") as fh:
                fh.write(json.dumps(json_safe(row)) + "\n")
                fh.flush()
        # Every rank calls save_checkpoint (it synchronises); rank 0 writes and renames.
        final = self.ckpt_dir / epoch_checkpoint_name(module.epoch)
        tmp = final.with_name(f".{final.name}.tmp")
        trainer.save_checkpoint(tmp, weights_only=False)  # full state, still plain types
        if trainer.is_global_zero:
            atomic_replace(tmp, final)
            if improved:
                write_weights_only(final, self.run_dir / "best.ckpt")
            # Only the newest checkpoint is resumed from: the older ones keep their weights.
            for epoch, path in list_epoch_checkpoints(self.ckpt_dir):
                if epoch < module.epoch and has_training_state(path):
                    write_weights_only(path, path)
        trainer.strategy.barrier("epoch checkpoint")
