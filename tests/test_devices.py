"""``devices.resolve_device`` / ``autocast``, the planner's move to a device, and ``--device`` on the verbs.

CUDA is absent on the CI machine: there ``--device cuda`` must be a usage error (exit 2) of ONE
line naming cuda, given before anything is loaded. The move itself is checked on torch's
``meta`` device (a device that is not the CPU, present everywhere): the network's weights and
every batch the simulator builds must be on it when the planner runs.
"""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from typer.testing import CliRunner

from gradcurriculum.cli import app
from gradcurriculum.devices import DEVICE_HELP, DeviceError, autocast, resolve_device

runner = CliRunner()
NO_CUDA = pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error of a machine without CUDA")


def test_resolve_device():
    assert resolve_device("cpu") == torch.device("cpu") and resolve_device(" CPU ") == torch.device("cpu")
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert resolve_device(None) == resolve_device("auto")
    for bad in ("tpu", "gpu", "cuda:x", "meta"):
        with pytest.raises(DeviceError, match="expected auto") as e:
            resolve_device(bad)
        assert "\n" not in str(e.value) and repr(bad) in str(e.value)


@NO_CUDA
def test_cuda_without_cuda_is_a_one_line_error():
    for spec in ("cuda", "cuda:0", "cuda:3"):
        with pytest.raises(DeviceError, match="CUDA is not available") as e:
            resolve_device(spec)
        assert "\n" not in str(e.value) and spec in str(e.value)


def test_autocast():
    a, b = torch.randn(4, 8), torch.randn(8, 3)
    with autocast(torch.device("cpu"), "fp32"):
        assert (a @ b).dtype == torch.float32
    with autocast(torch.device("cpu"), "bf16"):
        out = a @ b
    assert out.dtype == torch.bfloat16
    assert torch.allclose(out.float(), a @ b, rtol=0.05, atol=0.1)  # bf16 keeps ~3 significant digits
    with pytest.raises(DeviceError, match="precision 'fp8'"):
        autocast(torch.device("cpu"), "fp8")


def test_the_cli_takes_the_device_help_from_devices_which_imports_no_torch():
    import subprocess
    import sys

    from gradcurriculum.cli import _common

    assert DEVICE_HELP in _common.DEVICE.help
    probe = "import sys, gradcurriculum.devices as d; print(d.DEVICE_HELP != '' and 'torch' not in sys.modules)"
    assert subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout == "True\n"


@NO_CUDA
@pytest.mark.parametrize("verb", [
    ["evaluate", "--ckpt", "never-read.ckpt", "--data", "never-read"],
    ["evaluate-closed-loop", "--ckpt", "never-read.ckpt", "--data", "never-read"],
    ["evaluate-closed-loop", "--planner", "expert", "--data", "never-read"],
])
def test_device_cuda_without_cuda_exits_2_with_one_line(verb):
    r = runner.invoke(app, [*verb, "--device", "cuda"])
    assert r.exit_code == 2
    lines = r.output.strip().splitlines()
    assert len(lines) == 1, r.output
    assert "cuda" in lines[0] and "CUDA is not available" in lines[0]
    assert "never-read" not in r.output, "the device is checked before the inputs are read"


@pytest.fixture(scope="module")
def tiny_ckpt_and_store(tmp_path_factory, sumo_store):
    """A hand-written checkpoint of a seeded tiny planner, and the session's small SUMO store."""
    from gradcurriculum.planner.model import build_model
    from gradcurriculum.training.checkpoint import CKPT_FORMAT, CKPT_VERSION, META_KEY

    root = tmp_path_factory.mktemp("dev")
    torch.manual_seed(0)
    model = build_model("tiny", dropout=0.0)
    meta = {"format": CKPT_FORMAT, "version": CKPT_VERSION, "epoch": 0, "preset": "tiny",
            "planner_config": dataclasses.asdict(model.config)}
    ckpt = root / "tiny.ckpt"
    torch.save({META_KEY: meta, "state_dict": {f"model.{k}": v for k, v in model.state_dict().items()}}, ckpt)
    return ckpt, sumo_store, model


def test_evaluate_on_the_cpu_records_the_device(tiny_ckpt_and_store):
    from gradcurriculum.scenario.store import ScenarioStore
    from gradcurriculum.training.evaluate import evaluate_model

    ckpt, store, model = tiny_ckpt_and_store
    runs = {}
    for device in ("cpu", "auto"):
        r = runner.invoke(app, ["evaluate", "--ckpt", str(ckpt), "--data", str(store), "--device", device,
                                "--no-baselines", "--json"])
        assert r.exit_code == 0, r.output
        runs[device] = json.loads(r.output)
    if not torch.cuda.is_available():
        assert runs["cpu"] == runs["auto"], "auto is the CPU here"
    assert runs["cpu"]["device"] == "cpu"
    direct = evaluate_model(model, ScenarioStore(store), "val", batch_size=32)  # the network, not the file
    assert runs["cpu"]["loss"] == pytest.approx(direct["loss"], rel=1e-6)


class _Spy(torch.nn.Module):
    """Stands in for a GameFormer network: records where its weight and its input are, plans zeros."""

    def __init__(self):
        super().__init__()
        self.weight = torch.nn.Parameter(torch.zeros(1))
        self.seen: list[tuple[str, str]] = []

    def forward(self, batch):
        self.seen.append((self.weight.device.type, batch.ego_past.device.type))
        n = batch.ego_past.shape[0]
        return type("Out", (), {"plan": torch.zeros(n, 80, 3)})()


def test_the_closed_loop_moves_the_planner_and_its_batches(tiny_ckpt_and_store):
    from gradcurriculum.closedloop import (
        ConstantVelocityPlanner,
        GameFormerPlanner,
        evaluate_scenarios,
        scenarios_from_store,
    )
    from gradcurriculum.closedloop.evaluate import on_device, placement

    _ckpt, store, _model = tiny_ckpt_and_store
    scen = scenarios_from_store(store, "val", limit=2)
    spy = _Spy()
    planner = GameFormerPlanner(spy)
    evaluate_scenarios(scen, on_device(planner, "meta"), "nonreactive", 0.3, progress=False)
    assert spy.seen and set(spy.seen) == {("meta", "meta")}, "weights and batches on the device"
    reference = ConstantVelocityPlanner()
    assert on_device(reference, "meta") is reference, "numpy planners are left as they are"
    assert on_device(planner, "cpu") is planner, "on the CPU nothing changes"
    # Where a CUDA device goes: spawned local workers (CUDA does not survive a fork), one GPU per Ray task.
    assert placement("local", torch.device("cpu")) == ("cpu", 0, "fork")
    assert placement("local", torch.device("cuda:1")) == ("cuda:1", 0, "spawn")
    assert placement("ray", torch.device("cuda:1")) == ("cuda", 1, "fork")


def test_closed_loop_cli_on_the_cpu(tiny_ckpt_and_store):
    ckpt, store, _model = tiny_ckpt_and_store
    base = ["evaluate-closed-loop", "--ckpt", str(ckpt), "--data", str(store), "--limit", "2", "--horizon", "1",
            "--json"]
    out = {}
    for device in ("cpu", "auto"):
        r = runner.invoke(app, [*base, "--device", device])
        assert r.exit_code == 0, r.output
        out[device] = json.loads(r.output)
    assert out["cpu"]["device"] == "cpu" and out["cpu"]["planner"] == "gameformer"
    if not torch.cuda.is_available():
        assert out["cpu"] == out["auto"]
