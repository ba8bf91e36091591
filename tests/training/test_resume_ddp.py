"""Resume after kill -9 equals an uninterrupted run; DDP on 2 CPU processes (gloo) equals one process."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

from gradcurriculum.config import load_config
from gradcurriculum.training import TableWeighting, read_checkpoint, train
from gradcurriculum.training.checkpoint import planner_state_dict
from scenes import tiny_overrides

SRC = Path(__file__).resolve().parents[2] / "src"
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": f"{SRC}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "gradcurriculum.cli", *args]


def strip_wall(history):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in history]


def state(run_dir, epoch):
    return planner_state_dict(read_checkpoint(Path(run_dir) / "checkpoints" / f"epoch={epoch:02d}.ckpt"))


def run_and_kill(overrides: list[str], run_dir: Path, after: str, delay_s: float) -> None:
    """Start the CLI training, SIGKILL it ``delay_s`` after ``after`` appears in the run dir.

    stderr goes to a file, not a pipe: a full pipe would block the child, and waiting on it would hang."""
    log = run_dir.with_name(run_dir.name + ".stderr")
    with open(log, "wb") as err:
        proc = subprocess.Popen(cli("train", *overrides), env=ENV, stdout=subprocess.DEVNULL, stderr=err)
        try:
            deadline = time.time() + 120
            while not (run_dir / after).exists():
                assert proc.poll() is None, log.read_text()[-2000:]
                assert time.time() < deadline, "training never reached the kill point"
                time.sleep(0.005)
            time.sleep(delay_s)
        finally:
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
    assert not (run_dir / "DONE").exists(), "the run finished before the kill; nothing was tested"


def check_resume(store_dir, tmp_path, after, delay_s, *options):
    extra = ("epochs=4", "batch_size=2", *options)
    ref = train(load_config("paper", tiny_overrides(store_dir, tmp_path / "ref", *extra)))
    killed = tmp_path / "killed"
    overrides = tiny_overrides(store_dir, killed, *extra)
    run_and_kill(overrides, killed, after, delay_s)
    resumed = train(load_config("paper", overrides))  # the same command again
    assert not resumed.skipped
    if after.startswith("checkpoints/"):  # killed before the first checkpoint = a fresh start
        assert resumed.resumed_from is not None
    assert strip_wall(resumed.history) == strip_wall(ref.history)
    lines = (killed / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 4  # no duplicate epochs
    ref_state, res_state = state(ref.run_dir, 4), state(killed, 4)
    assert all(torch.equal(ref_state[k], res_state[k]) for k in ref_state)


def test_resume_after_kill_equals_uninterrupted_run(store_dir, tmp_path):
    check_resume(store_dir, tmp_path, "checkpoints/epoch=01.ckpt", 0.05)


def test_resume_with_weight_averaging_equals_uninterrupted_run(store_dir, tmp_path):
    # The average and its step count travel in the full checkpoint; a resume that lost them would
    # restart the average from the live weights and end elsewhere.
    check_resume(store_dir, tmp_path, "checkpoints/epoch=02.ckpt", 0.05, "ema_decay=0.9")


@pytest.mark.slow
@pytest.mark.parametrize("after, delay_s", [("config.yaml", 0.0), ("checkpoints/epoch=02.ckpt", 0.0),
                                            ("checkpoints/epoch=02.ckpt", 0.2), ("metrics.jsonl", 0.0)])
def test_resume_after_kill_at_other_points(store_dir, tmp_path, after, delay_s):
    check_resume(store_dir, tmp_path, after, delay_s)


DDP_SCRIPT = textwrap.dedent("""
    import sys
    import torch
    from gradcurriculum.config import load_config
    from gradcurriculum.scenario.store import ScenarioStore
    from gradcurriculum.training import TableWeighting, train

    torch.set_num_threads(1)
    store_dir, out = sys.argv[1], sys.argv[2]
    store = ScenarioStore(store_dir)
    ids = store.scenario_ids[store.rows("train")]
    weights = TableWeighting({s: (0.0 if i == 0 else 1.0 + i % 3) for i, s in enumerate(ids)})
    cfg = load_config("paper", [f"data={store_dir}", f"out={out}", "preset=tiny", "seed=7", "epochs=2",
                                "batch_size=2", "accumulate=1", "lr=1e-3", "progress_bar=false", "accelerator=cpu",
                                "devices=2", "strategy=ddp", "planner_overrides.dropout=0.0"])
    train(cfg, weights)
""")


def test_ddp_two_cpu_processes_equal_one_process_with_the_global_batch(store_dir, tmp_path):
    script = tmp_path / "ddp_train.py"
    script.write_text(DDP_SCRIPT)
    out = tmp_path / "ddp"
    proc = subprocess.run([sys.executable, str(script), str(store_dir), str(out)], env=ENV, capture_output=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr.decode()[-3000:]
    assert (out / "DONE").is_file()

    ids = __import__("gradcurriculum.scenario.store", fromlist=["ScenarioStore"]).ScenarioStore(store_dir)
    ids = ids.scenario_ids[ids.rows("train")]
    weights = TableWeighting({s: (0.0 if i == 0 else 1.0 + i % 3) for i, s in enumerate(ids)})
    overrides = tiny_overrides(store_dir, tmp_path / "single", "batch_size=4", "lr_step_epochs=5",
                               "planner_overrides.dropout=0.0")
    single = train(load_config("paper", overrides), weights)
    ddp_state, one_state = state(out, 2), state(single.run_dir, 2)
    # Key biases and mode-score biases have a mathematically zero gradient (softmax is shift
    # invariant), so Adam turns their float noise into +-lr steps; every other tensor must agree.
    noise_only = ("in_proj_bias", "head.score.")
    compared = [k for k in one_state if not any(s in k for s in noise_only)]
    assert len(compared) > 0.8 * len(one_state)
    for k in compared:
        torch.testing.assert_close(ddp_state[k], one_state[k], atol=2e-5, rtol=1e-4, msg=k)
    ddp_rows = [__import__("json").loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in ddp_rows] == [1, 2]
    assert ddp_rows[-1]["val_num_scenarios"] == 4  # both ranks' validation shares summed
    assert ddp_rows[-1]["val_loss"] == pytest.approx(single.final["val_loss"], rel=1e-4)
    assert ddp_rows[-1]["train_loss"] == pytest.approx(single.final["train_loss"], rel=1e-4)
