"""Shared fixtures. Helpers that tests import directly live in ``scenes.py`` (tests/ is on sys.path)."""

from pathlib import Path

import pytest

from scenes import SUMO_MIN_SIMS, SUMO_NET, SUMO_RECORD_S, make_items, make_sumo_store


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """One intra-op thread for every test module: the tiny models run fastest that way, and on a
    shared 2-core machine oversubscribed OpenMP threads make small ops tens of times slower."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def small_store(tmp_path):
    from gradcurriculum.scenario.store import write_store

    items = make_items(12, seed=1) + make_items(4, seed=2, split="val")
    return write_store(tmp_path / "store", items), items


@pytest.fixture
def short_sumo(monkeypatch) -> Path:
    """The settings of ``make_sumo_store`` for this test's in-process ``data synth`` (local workers; a Ray
    worker imports the module afresh and would simulate ``RECORD_S`` seconds); the test network's path."""
    from gradcurriculum.sim.sumo import source as sumo

    monkeypatch.setattr(sumo, "RECORD_S", SUMO_RECORD_S)
    monkeypatch.setattr(sumo, "MIN_SIMS_PER_SPLIT", SUMO_MIN_SIMS)
    return SUMO_NET


@pytest.fixture(scope="session")
def sumo_store(tmp_path_factory) -> Path:
    """One small SUMO store (40 train + 10 val windows on ``SUMO_NET``, seed 0) shared by the whole session.
    READ-ONLY: a test that changes a store copies this one first (``shutil.copytree``)."""
    return make_sumo_store(tmp_path_factory.mktemp("sumo_session") / "store", train=40, val=10, seed=0)


def pytest_report_header(config):
    """The machine in CI's log: a failure from a full disk or a small machine then reads as such."""
    import os
    import shutil
    import tempfile

    free = {d: shutil.disk_usage(d).free / 2**30 for d in (tempfile.gettempdir(), os.getcwd())}
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30 if hasattr(os, "sysconf") else float("nan")
    disks = ", ".join(f"{d} {gb:.1f} GiB" for d, gb in free.items())
    return f"machine: {os.cpu_count()} cores, {mem:.1f} GiB memory; disk free: {disks}"


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray instance (2 CPUs) per test module that asks for it, shut down after the module:
    ``parallel.ray_session`` then reuses it instead of paying Ray's start-up per call, and no Ray
    threads are left in the pytest process while later modules fork worker pools."""
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'gradcurriculum[ray]')")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()
