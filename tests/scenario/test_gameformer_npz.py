"""GameFormer .npz interchange: lossless round trips and every bad-input case."""

import zipfile

import numpy as np
import pytest

from gradcurriculum.scenario.contract import FIELDS
from gradcurriculum.scenario.sources.gameformer_npz import (
    NpzError,
    export_npz_dir,
    import_npz_dir,
    read_npz,
    sample_to_npz_arrays,
)
from gradcurriculum.scenario.store import ScenarioStore
from scenes import make_items

NPZ_KEYS = ["map_name", "token", "ego_agent_past", "ego_agent_future", "neighbor_agents_past",
            "neighbor_agents_future", "lanes", "crosswalks", "route_lanes"]


def write_npz_dir(root, items, **override):
    root.mkdir(parents=True, exist_ok=True)
    for sample, meta in items:
        arrays = sample_to_npz_arrays(sample, meta["map_name"], meta["token"])
        arrays.update(override)
        np.savez(root / f"{meta['map_name']}_{meta['token']}.npz", **arrays)
    return root


def test_npz_to_store_to_npz_is_bit_exact(tmp_path):
    src = write_npz_dir(tmp_path / "src", make_items(6))
    import_npz_dir(src, tmp_path / "store", progress=False)
    export_npz_dir(tmp_path / "store", tmp_path / "back", progress=False)
    originals = sorted(src.glob("*.npz"))
    exported = sorted((tmp_path / "back").glob("*.npz"))
    assert [p.name for p in originals] == [p.name for p in exported]
    for a, b in zip(originals, exported, strict=True):
        with np.load(a) as x, np.load(b) as y:
            assert sorted(x.files) == sorted(y.files) == sorted(NPZ_KEYS)
            for k in x.files:
                assert x[k].dtype == y[k].dtype and np.array_equal(x[k], y[k]), (a.name, k)


def test_store_to_npz_to_store_keeps_arrays_and_recoverable_masks(small_store, tmp_path):
    path, _ = small_store
    export_npz_dir(path, tmp_path / "npz", progress=False)
    assert sorted(p.name for p in (tmp_path / "npz").iterdir()) == ["train", "val"]
    import_npz_dir(tmp_path / "npz", tmp_path / "again", split_from_subdirs=True, progress=False)
    a, b = ScenarioStore(path), ScenarioStore(tmp_path / "again")
    order = b.row_of(a.scenario_ids)
    assert (b.manifest["split"].to_numpy()[order] == a.manifest["split"].to_numpy()).all()
    for f in FIELDS:
        if f.name == "neighbors_past_valid":  # per-frame history validity is not in the .npz format
            assert np.array_equal(b.arrays[f.name][order].any(-1), a.arrays["neighbors_valid"])
            continue
        assert np.array_equal(b.arrays[f.name][order], a.arrays[f.name]), f.name


def test_masks_derived_from_release_zeros(tmp_path):
    src = write_npz_dir(tmp_path / "src", make_items(1))
    sample, meta = read_npz(next(src.glob("*.npz")))
    original = make_items(1)[0][0]
    assert np.array_equal(sample["neighbors_valid"], original["neighbors_valid"])
    assert np.array_equal(sample["neighbors_future_valid"], original["neighbors_future_valid"])
    assert np.array_equal(sample["lanes_valid"], original["lanes_valid"])
    assert meta["source"] == "gameformer_npz" and meta["scenario_type"] == "unknown"


def _one_npz(tmp_path, **override):
    return next(write_npz_dir(tmp_path / "src", make_items(1), **override).glob("*.npz"))


def test_missing_key(tmp_path):
    path = _one_npz(tmp_path)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files if k != "route_lanes"}
    np.savez(path, **arrays)
    with pytest.raises(NpzError, match=rf"{path.name}.*missing key 'route_lanes'"):
        read_npz(path)


def test_wrong_shape(tmp_path):
    path = _one_npz(tmp_path, lanes=np.zeros((40, 20, 7), np.float32))
    with pytest.raises(NpzError, match=r"'lanes' is float32 \(40, 20, 7\), expected float32 \(40, 50, 7\)"):
        read_npz(path)


def test_wrong_dtype(tmp_path):
    path = _one_npz(tmp_path, ego_agent_future=np.zeros((80, 3), np.float64))
    with pytest.raises(NpzError, match=r"'ego_agent_future' is float64.*expected float32"):
        read_npz(path)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nan_or_inf(tmp_path, bad):
    arr = np.zeros((21, 7), np.float32)
    arr[3, 2] = bad
    path = _one_npz(tmp_path, ego_agent_past=arr)
    with pytest.raises(NpzError, match="'ego_agent_past' contains NaN or inf"):
        read_npz(path)


def test_object_array_is_refused_not_unpickled(tmp_path):
    path = _one_npz(tmp_path, crosswalks=np.array([{"evil": 1}], dtype=object))
    with pytest.raises(NpzError, match="'crosswalks' is an object array"):
        read_npz(path)


def test_corrupt_file(tmp_path):
    path = _one_npz(tmp_path)
    path.write_bytes(path.read_bytes()[:500])
    with pytest.raises(NpzError, match=f"{path.name}.*not a readable .npz"):
        read_npz(path)
    garbage = tmp_path / "src" / "garbage.npz"
    garbage.write_bytes(b"not a zip at all")
    with pytest.raises(NpzError, match="garbage.npz"):
        read_npz(garbage)


def test_string_key_of_wrong_kind(tmp_path):
    path = _one_npz(tmp_path, token=np.array([1, 2, 3]))
    with pytest.raises(NpzError, match="'token'.*expected a 0-d unicode string"):
        read_npz(path)


def test_bad_file_stops_import_and_writes_nothing(tmp_path):
    src = write_npz_dir(tmp_path / "src", make_items(5))
    bad = sorted(src.glob("*.npz"))[2]
    with zipfile.ZipFile(bad, "w") as z:
        z.writestr("lanes.npy", b"broken")
    with pytest.raises(NpzError, match=bad.name):
        import_npz_dir(src, tmp_path / "store", progress=False)
    assert not (tmp_path / "store").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["src"], "no temporary store left behind"


def test_skip_invalid_reports_every_skipped_file(tmp_path):
    src = write_npz_dir(tmp_path / "src", make_items(6))
    files = sorted(src.glob("*.npz"))
    files[1].write_bytes(b"junk")
    np.savez(files[4], **{**dict(np.load(files[4])), "lanes": np.zeros((1,), np.float32)})
    report = import_npz_dir(src, tmp_path / "store", skip_invalid=True, workers=2, progress=False)
    assert report.written == 4 and len(report.skipped) == 2
    assert files[1].name in report.skipped[0] and files[4].name in report.skipped[1]
    assert "'lanes'" in report.skipped[1]
    assert len(ScenarioStore(tmp_path / "store")) == 4
