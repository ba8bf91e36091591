"""The dataset store: round trip, batches, atomic writes, format versions, bad files."""

import json

import numpy as np
import pytest
import torch

from gradcurriculum.scenario.batch import ScenarioBatch
from gradcurriculum.scenario.contract import FIELDS
from gradcurriculum.scenario.info import store_info
from gradcurriculum.scenario.store import (
    CONTENT_HASH_VERSION,
    FORMAT_VERSION,
    ScenarioDataset,
    ScenarioStore,
    StoreError,
    StoreWriter,
    content_hash,
    write_store,
)
from scenes import make_items


def test_round_trip_bit_exact(small_store):
    path, items = small_store
    store = ScenarioStore(path)
    assert len(store) == 16
    for row, (sample, meta) in enumerate(items):
        got = store.sample(row)
        for f in FIELDS:
            assert got[f.name].dtype == f.dtype
            assert np.array_equal(got[f.name], sample[f.name]), f.name
        assert store.manifest.iloc[row]["scenario_id"] == meta["scenario_id"]
    assert store.rows("val").tolist() == [12, 13, 14, 15]


def test_fields_are_memory_mapped(small_store):
    store = ScenarioStore(small_store[0])
    assert all(isinstance(a, np.memmap) for a in store.arrays.values())


def test_batch_gather_any_order(small_store):
    path, items = small_store
    store = ScenarioStore(path)
    rows = np.array([7, 2, 11, 2])
    batch = store.batch(rows)
    assert isinstance(batch, ScenarioBatch) and len(batch) == 4
    assert batch.index.tolist() == rows.tolist()
    for j, r in enumerate(rows):
        assert torch.equal(batch.lanes[j], torch.from_numpy(items[r][0]["lanes"]))
        assert torch.equal(batch.neighbors_future_valid[j], torch.from_numpy(items[r][0]["neighbors_future_valid"]))
    assert batch.lanes_valid.dtype == torch.bool


def test_dataloader_batches_with_getitems(small_store):
    ds = ScenarioDataset(small_store[0], split="train")
    loader = torch.utils.data.DataLoader(ds, batch_size=5, shuffle=False, collate_fn=ScenarioDataset.collate)
    batches = list(loader)
    assert [len(b) for b in batches] == [5, 5, 2]
    assert torch.cat([b.index for b in batches]).tolist() == list(range(12))


def test_row_of_unknown_id_names_it(small_store):
    store = ScenarioStore(small_store[0])
    with pytest.raises(KeyError, match="nope"):
        store.row_of(["nope"])


def test_existing_store_is_not_overwritten_without_permission(small_store, tmp_path):
    path, _ = small_store
    before = (path / "ego_past.npy").read_bytes()
    with pytest.raises(FileExistsError):
        write_store(path, make_items(2, seed=9))
    assert (path / "ego_past.npy").read_bytes() == before
    write_store(path, make_items(3, seed=9), overwrite=True)
    assert len(ScenarioStore(path)) == 3
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "no temporary directories left"


def test_error_midway_publishes_nothing(tmp_path):
    items = make_items(3)
    items[2][0]["lanes"][0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="lanes.*NaN"):
        write_store(tmp_path / "s", items)
    assert not (tmp_path / "s").exists()
    assert list(tmp_path.iterdir()) == []


def test_wrong_shape_and_duplicate_ids_rejected(tmp_path):
    items = make_items(2)
    with StoreWriter(tmp_path / "s") as w:
        bad = dict(items[0][0])
        bad["route_lanes"] = bad["route_lanes"][:5]
        with pytest.raises(ValueError, match=r"route_lanes.*\(5, 50, 3\).*expected"):
            w.add(bad, items[0][1])
        w.add(*items[0])
        with pytest.raises(ValueError, match="duplicate scenario_id"):
            w.add(items[1][0], items[0][1])


@pytest.mark.parametrize("version", [FORMAT_VERSION + 1, 0])
def test_other_format_version_is_a_clear_error(small_store, version):
    path, _ = small_store
    schema = json.loads((path / "schema.json").read_text())
    schema["format_version"] = version
    (path / "schema.json").write_text(json.dumps(schema))
    with pytest.raises(StoreError, match=f"version {version}.*reads.*version {FORMAT_VERSION}"):
        ScenarioStore(path)


def test_truncated_field_file_is_named(small_store):
    path, _ = small_store
    f = path / "lanes.npy"
    f.write_bytes(f.read_bytes()[:1000])
    with pytest.raises(StoreError, match="lanes.npy"):
        ScenarioStore(path)


def test_schema_records_shapes_and_hash(small_store):
    path, _ = small_store
    schema = json.loads((path / "schema.json").read_text())
    assert schema["fields"]["neighbors_past"] == {"shape": [20, 21, 11], "dtype": "<f4"}
    assert len(schema["content_hash"]) == 64
    other = write_store(path.parent / "other", make_items(12, seed=1) + make_items(4, seed=2, split="val"))
    assert json.loads((other / "schema.json").read_text())["content_hash"] == schema["content_hash"]
    third = write_store(path.parent / "third", make_items(12, seed=3) + make_items(4, seed=2, split="val"))
    assert json.loads((third / "schema.json").read_text())["content_hash"] != schema["content_hash"]


def test_content_hash_covers_the_split(small_store):
    path, _ = small_store
    resplit = make_items(12, seed=1) + make_items(4, seed=2, split="val")
    resplit[0][1]["split"] = "val"  # same ids, same bytes, one row moved to val
    other = write_store(path.parent / "resplit", resplit)
    assert ScenarioStore(other).content_hash != ScenarioStore(path).content_hash
    assert ScenarioStore(path).schema["content_hash_version"] == CONTENT_HASH_VERSION


def test_v1_hash_of_older_stores_still_verifies(small_store):
    """A store written before the hash covered the split carries a v1 hash and no content_hash_version."""
    path, _ = small_store
    store = ScenarioStore(path)
    v1 = content_hash(path, store.manifest, version=1)
    assert v1 != store.content_hash
    schema = json.loads((path / "schema.json").read_text())
    schema["content_hash"] = v1
    del schema["content_hash_version"]
    (path / "schema.json").write_text(json.dumps(schema))
    assert store_info(ScenarioStore(path), verify=True)["content_hash_verified"] is True


def test_failed_close_removes_the_temporary_directory(tmp_path, monkeypatch):
    import gradcurriculum.scenario.store as store_mod

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(store_mod, "content_hash", boom)
    with pytest.raises(OSError, match="disk full"):
        write_store(tmp_path / "s", make_items(2))
    assert list(tmp_path.iterdir()) == []
