"""`data corrupt`: each kind changes exactly its rows and fields, validation stays byte-identical, partners
differ, the column and settings survive split / merge / filter / npz round trips, bad arguments fail in one line."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from gradcurriculum.cli import app
from gradcurriculum.scenario.contract import DT_S, FIELDS, NUM_FUTURE
from gradcurriculum.scenario.corrupt import KIND_FIELDS, KINDS
from gradcurriculum.scenario.info import store_info
from gradcurriculum.scenario.store import ScenarioStore, write_store
from scenes import make_items

runner = CliRunner()
N_TRAIN, N_VAL = 40, 10
T_S = np.arange(1, NUM_FUTURE + 1) * DT_S  # [s] future step times
STATIONARY = [0, 4, 8, 12]  # ego does not move
IDENTICAL = list(range(3, 40, 4))  # moving futures within 0.8 m of each other: never partners of each other
TURNING = list(range(1, N_TRAIN, 4))  # lateral offset 3.5 or -3 m: the only reverse-turn candidates


def invoke(*args, code=0):
    r = runner.invoke(app, ["data", *map(str, args)])
    assert r.exit_code == code, r.output + (repr(r.exception) if r.exception and code == 0 else "")
    return r


def _smoothstep(u):
    u = np.clip(u, 0, 1)
    return u * u * (3 - 2 * u)


def _future(i: int) -> np.ndarray:
    """Hand-made ego future of training row i (80, 3): x forward, y left, heading along the path."""
    if i in STATIONARY:
        return np.zeros((NUM_FUTURE, 3), np.float32)
    v = 5.0 + 0.01 * IDENTICAL.index(i) if i in IDENTICAL else 2.0 + 0.25 * i  # [m/s]; 0.25 m/s: 2 m at 8 s
    amp = (3.5 if i % 8 == 1 else -3.0) if i in TURNING else (1.5 if i % 4 == 2 else 0.0)  # [m]
    u = T_S / 4.0
    x, y = v * T_S, amp * _smoothstep(u)
    dy = amp * 6 * u * (1 - u) * (u < 1) / 4.0  # d/dt of the smoothstep lane change
    return np.stack([x, y, np.arctan2(dy, np.full_like(dy, v))], -1).astype(np.float32)


def _map(sample: dict, i: int) -> None:
    """Four parallel lanes (the route is the ego's) shifted laterally by 3.5 m x (i % 3), +1 m from row 30
    on (1 m: the same map, by the 2 m rule); every 7th row lacks its leftmost lane."""
    shift = 3.5 * (i % 3) + (1.0 if i >= 30 else 0.0)
    xs = np.linspace(-50, 50, 50)
    for name in ("lanes", "lanes_valid", "route_lanes", "route_lanes_valid"):
        sample[name][:] = 0
    offsets = [-3.5, 0.0, 3.5] + ([] if i % 7 == 0 else [7.0])
    for j, off in enumerate(offsets):
        sample["lanes"][j, :, 0], sample["lanes"][j, :, 1], sample["lanes"][j, :, 3] = xs, off + shift, 1.0
        sample["lanes_valid"][j] = True
    sample["route_lanes"][0, :, 0], sample["route_lanes"][0, :, 1] = xs, shift
    sample["route_lanes_valid"][0] = True


@pytest.fixture(scope="module")
def src(tmp_path_factory):
    """40 train rows with hand-made futures and maps (see the constants above) + 10 val rows."""
    items = make_items(N_TRAIN, seed=3) + make_items(N_VAL, seed=4, split="val")
    for i, (sample, _) in enumerate(items):
        sample["ego_future"] = _future(i % N_TRAIN)
        _map(sample, i % N_TRAIN)
    return write_store(tmp_path_factory.mktemp("corrupt") / "src", items)


def _changed(a: ScenarioStore, b: ScenarioStore) -> dict[int, set[str]]:
    """Row -> the fields whose bytes differ (stores of the same rows in the same order)."""
    assert list(a.scenario_ids) == list(b.scenario_ids)
    out: dict[int, set[str]] = {}
    for f in FIELDS:
        x, y = np.asarray(a.arrays[f.name]), np.asarray(b.arrays[f.name])
        for r in np.flatnonzero((x.reshape(len(x), -1) != y.reshape(len(y), -1)).any(1)):
            out.setdefault(int(r), set()).add(f.name)
    return out


def _corrupt(src, out, kind, fraction=0.25, seed=0, *extra):
    r = invoke("corrupt", src, "--out", out, "--fraction", fraction, "--kind", kind, "--seed", seed, *extra)
    return ScenarioStore(out), r


@pytest.mark.parametrize("kind", KINDS)
def test_each_kind_changes_exactly_its_rows_and_fields_and_never_validation(src, tmp_path, kind):
    source = ScenarioStore(src)
    out, r = _corrupt(src, tmp_path / "c", kind)
    changed = _changed(source, out)
    flagged = np.flatnonzero(out.manifest["corrupted"].to_numpy())
    assert out.manifest["corrupted"].dtype == bool
    assert sorted(changed) == flagged.tolist(), "corrupted column == rows whose bytes changed"
    assert len(flagged) == round(0.25 * N_TRAIN) == out.schema["corruption"]["num_corrupted"]
    assert all(fields <= set(KIND_FIELDS[kind]) for fields in changed.values())
    assert set(out.manifest["split"].iloc[flagged]) == {"train"}
    for row in source.rows("val"):  # validation: every field's bytes as in the source
        for f in FIELDS:
            assert np.asarray(out.arrays[f.name][row]).tobytes() == np.asarray(source.arrays[f.name][row]).tobytes()
    block = out.schema["corruption"]
    assert {k: block[k] for k in ("kind", "fraction", "seed", "num_train", "num_requested")} == {
        "kind": kind, "fraction": 0.25, "seed": 0, "num_train": N_TRAIN, "num_requested": 10}
    assert block["fields"] == list(KIND_FIELDS[kind]) and block["corrupted_by_split"] == {"train": 10}
    assert block["sigma_m"] == (2.0 if kind == "noisy-future" else None)
    assert f"corrupted 10 of {N_TRAIN} training scenarios" in r.output
    assert out.content_hash != source.content_hash
    assert store_info(out, verify=True)["content_hash_verified"]
    pd_cols = [c for c in out.manifest.columns if c != "corrupted"]
    assert out.manifest[pd_cols].equals(source.manifest[pd_cols])


def test_swap_future_is_a_derangement_of_moving_futures_that_differ(src, tmp_path):
    source = ScenarioStore(src)
    out, _ = _corrupt(src, tmp_path / "c", "swap-future", 0.5, 1)
    rows = np.flatnonzero(out.manifest["corrupted"].to_numpy())
    old, new = np.asarray(source.arrays["ego_future"])[rows], np.asarray(out.arrays["ego_future"])[rows]
    assert not set(rows) & set(STATIONARY)
    assert out.schema["corruption"]["num_qualified"] == N_TRAIN - len(STATIONARY)
    # each new future is the old future of another corrupted row, each used once
    donor = [[j for j in range(len(rows)) if np.array_equal(new[i], old[j])] for i in range(len(rows))]
    assert all(len(d) >= 1 for d in donor)
    assert sorted(map(tuple, new.reshape(len(rows), -1).tolist())) == sorted(map(tuple, old.reshape(len(rows), -1)
                                                                               .tolist()))
    gap = np.linalg.norm(new[..., :2] - old[..., :2], axis=-1).max(1)  # (k,) max point distance
    assert (gap > 1.0).all(), "every partner's future differs by more than 1 m"


def _hausdorff(a, b) -> float:
    if len(a) == 0 or len(b) == 0:
        return 0.0 if len(a) == len(b) else np.inf
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    return max(d.min(0).max(), d.min(1).max())


def test_stale_map_partners_have_maps_that_differ(src, tmp_path):
    source = ScenarioStore(src)
    out, _ = _corrupt(src, tmp_path / "c", "stale-map", 0.5, 2)
    rows = np.flatnonzero(out.manifest["corrupted"].to_numpy())
    assert len(rows) == 20
    for r in rows:
        gaps = []
        for name in ("lanes", "route_lanes"):
            pts = [np.asarray(s.arrays[name][r])[..., :2][np.asarray(s.arrays[f"{name}_valid"][r])]
                   for s in (source, out)]
            gaps.append(_hausdorff(*pts))
        assert max(gaps) > 2.0, f"row {r}: its stale map is the same map (within 2 m)"
    assert (np.asarray(out.arrays["lanes"])[rows] != np.asarray(source.arrays["lanes"])[rows]).any()
    assert (np.asarray(out.arrays["lanes_valid"])[rows] != np.asarray(source.arrays["lanes_valid"])[rows]).any(), \
        "the masks travel with the lanes"


def test_reverse_turn_touches_only_qualifying_rows_and_reports_shortfall(src, tmp_path):
    source = ScenarioStore(src)
    out, r = _corrupt(src, tmp_path / "c", "reverse-turn", 0.5, 0)  # 20 asked, 10 qualify
    rows = np.flatnonzero(out.manifest["corrupted"].to_numpy())
    assert rows.tolist() == TURNING
    block = out.schema["corruption"]
    assert (block["num_requested"], block["num_qualified"], block["num_corrupted"], block["shortfall"]) == (
        20, 10, 10, True)
    assert "10 qualify, 20 asked" in r.output and "fewer than the 20 asked" in r.output
    old, new = np.asarray(source.arrays["ego_future"])[rows], np.asarray(out.arrays["ego_future"])[rows]
    np.testing.assert_array_equal(new[..., 0], old[..., 0])
    np.testing.assert_array_equal(new[..., 1:], -old[..., 1:])
    # with enough candidates: a subset of them, no shortfall
    out, _ = _corrupt(src, tmp_path / "d", "reverse-turn", 0.1, 0)
    rows = np.flatnonzero(out.manifest["corrupted"].to_numpy())
    assert len(rows) == 4 and set(rows) <= set(TURNING) and not out.schema["corruption"]["shortfall"]


def test_noisy_future_has_the_stated_sigma_is_smooth_and_starts_at_the_present(src, tmp_path):
    source = ScenarioStore(src)
    for sigma in (2.0, 0.5):
        out, _ = _corrupt(src, tmp_path / f"c{sigma}", "noisy-future", 1.0, 5, "--sigma", sigma)
        assert out.schema["corruption"]["sigma_m"] == sigma
        rows = source.rows("train")
        assert out.manifest["corrupted"].iloc[rows].all()
        noise = (np.asarray(out.arrays["ego_future"], np.float64)[rows, :, :2]
                 - np.asarray(source.arrays["ego_future"], np.float64)[rows, :, :2])  # (40, 80, 2)
        std = noise[:, 10:].std()  # full strength from 1 s on
        assert 0.85 * sigma < std < 1.15 * sigma
        assert np.abs(noise[:, 0]).max() < 0.3 * sigma, "the first step stays near the present pose"
        # white noise of the same sigma has second differences of std sigma * sqrt(6)
        second = np.diff(noise[:, 10:], n=2, axis=1).std()
        assert second < 0.05 * sigma * np.sqrt(6)


def test_noisy_future_headings_follow_the_noisy_path(src, tmp_path):
    source = ScenarioStore(src)
    out, _ = _corrupt(src, tmp_path / "c", "noisy-future", 1.0, 5)
    new, old = np.asarray(out.arrays["ego_future"], np.float64), np.asarray(source.arrays["ego_future"])
    for r in source.rows("train"):
        if r in STATIONARY:  # never moving: the path has no direction, the heading is kept
            continue
        xy = np.concatenate([[[0.0, 0.0]], new[r, :, :2]])  # the present pose first
        vel = (xy[2:] - xy[:-2]) / (2 * DT_S)  # central differences at steps 1 .. 79
        speed = np.linalg.norm(vel, axis=-1)
        moving = speed > 1.0
        direction = np.arctan2(vel[:, 1], vel[:, 0])
        err = np.angle(np.exp(1j * (new[r, :-1, 2] - direction)))[moving]
        assert moving.sum() > 60 and np.abs(err).max() < 0.05, f"row {r}"
    for r in STATIONARY:  # a stationary ego drifts but keeps its heading
        np.testing.assert_array_equal(new[r, :, 2], old[r, :, 2])


def test_column_and_settings_survive_split_merge_and_filter(src, tmp_path):
    out, _ = _corrupt(src, tmp_path / "c", "swap-future", 0.25, 0)
    block = {k: v for k, v in out.schema["corruption"].items() if k != "corrupted_by_split"}
    flagged = dict(zip(out.scenario_ids, out.manifest["corrupted"], strict=True))

    def check(path, expect_by_split=None):
        s = ScenarioStore(path)
        assert s.manifest["corrupted"].dtype == bool
        for sid, c in zip(s.scenario_ids, s.manifest["corrupted"], strict=True):
            assert c == flagged.get(sid, False), sid
        got = s.schema["corruption"]
        assert {k: v for k, v in got.items() if k != "corrupted_by_split"} == block
        counts = s.manifest["split"][s.manifest["corrupted"]].value_counts().to_dict()
        assert got["corrupted_by_split"] == {str(k): int(v) for k, v in counts.items()}
        if expect_by_split is not None:
            assert got["corrupted_by_split"] == expect_by_split
        return s

    invoke("split", tmp_path / "c", "--out", tmp_path / "split", "--val-fraction", 0.3, "--seed", 1)
    split = check(tmp_path / "split")
    assert sum(split.schema["corruption"]["corrupted_by_split"].values()) == 10
    clean = write_store(tmp_path / "clean", make_items(5, seed=9))
    invoke("merge", tmp_path / "c", clean, "--out", tmp_path / "merged")
    merged = check(tmp_path / "merged", {"train": 10})
    assert not merged.manifest["corrupted"].iloc[-5:].any()
    other = write_store(tmp_path / "other", make_items(6, seed=11))  # a second corrupted store, other settings
    invoke("corrupt", other, "--out", tmp_path / "other-c", "--fraction", 0.5, "--kind", "noisy-future", "--seed", 0)
    invoke("merge", tmp_path / "c", tmp_path / "other-c", "--out", tmp_path / "mixed")
    mixed = ScenarioStore(tmp_path / "mixed").schema["corruption"]
    assert mixed["kind"] == "mixed" and [p["kind"] for p in mixed["parts"]] == ["swap-future", "noisy-future"]
    assert mixed["corrupted_by_split"] == {"train": 13}
    invoke("filter", tmp_path / "c", "--out", tmp_path / "val", "--split", "val")
    check(tmp_path / "val", {})
    invoke("filter", tmp_path / "c", "--out", tmp_path / "a", "--types", "a")
    a = check(tmp_path / "a")
    assert a.schema["corruption"]["corrupted_by_split"]["train"] == int(
        out.manifest["corrupted"][out.manifest["scenario_type"] == "a"].sum())


def test_column_and_settings_survive_npz_export_and_import(src, tmp_path):
    out, _ = _corrupt(src, tmp_path / "c", "stale-map", 0.25, 3)
    invoke("export-npz", tmp_path / "c", "--out", tmp_path / "npz")
    assert (tmp_path / "npz" / "gradcurriculum_manifest.parquet").is_file()
    assert json.loads((tmp_path / "npz" / "gradcurriculum_schema.json").read_text())["corruption"] == \
        out.schema["corruption"]
    invoke("import-npz", tmp_path / "npz", "--out", tmp_path / "back", "--split-from-subdirs", "--workers", 2,
           "--no-progress")
    back = ScenarioStore(tmp_path / "back")
    by_token = dict(zip(out.manifest["token"], out.manifest["corrupted"], strict=True))
    assert back.manifest["corrupted"].dtype == bool
    assert [by_token[t] for t in back.manifest["token"]] == back.manifest["corrupted"].tolist()
    assert back.manifest["corrupted"].sum() == 10
    assert back.schema["corruption"] == out.schema["corruption"]
    rows = back.row_of(back.manifest["scenario_id"][back.manifest["corrupted"]])
    src_rows = out.row_of(out.scenario_ids[out.manifest["corrupted"].to_numpy()])
    for f in KIND_FIELDS["stale-map"]:  # the corrupted maps themselves made the round trip
        assert {np.asarray(back.arrays[f][r]).tobytes() for r in rows} == \
            {np.asarray(out.arrays[f][r]).tobytes() for r in src_rows}
    # a plain store exports no sidecar
    invoke("export-npz", src, "--out", tmp_path / "plain")
    assert sorted(p.name for p in (tmp_path / "plain").iterdir()) == ["train", "val"]


def test_same_seed_same_store_other_seed_other_rows(src, tmp_path):
    a, _ = _corrupt(src, tmp_path / "a", "noisy-future", 0.25, 7)
    b, _ = _corrupt(src, tmp_path / "b", "noisy-future", 0.25, 7)
    c, _ = _corrupt(src, tmp_path / "c", "noisy-future", 0.25, 8)
    assert a.content_hash == b.content_hash != c.content_hash
    assert not a.manifest["corrupted"].equals(c.manifest["corrupted"])


def test_corrupted_store_is_read_by_training_data_and_the_val_filter(src, tmp_path):
    """The extra bool column is kept by the reader and does not disturb the training batches."""
    from gradcurriculum.scenario.store import ScenarioDataset

    out, _ = _corrupt(src, tmp_path / "c", "swap-future")
    ds = ScenarioDataset(out, "train")
    batch = ScenarioDataset.collate(ds.__getitems__(list(range(8))))
    assert len(ds) == N_TRAIN and batch is not None
    assert "corrupted" in store_info(out)["extra_columns"]
    assert out.manifest.eval("corrupted").sum() == 10  # the valuation's --val-filter queries the manifest


@pytest.mark.parametrize("args, message", [
    (["--fraction", 0, "--kind", "swap-future"], "--fraction 0.0 is not in (0, 1]"),
    (["--fraction", 1.5, "--kind", "swap-future"], "--fraction 1.5 is not in (0, 1]"),
    (["--fraction", 0.1, "--kind", "flip"], "--kind 'flip' is not a corruption kind"),
    (["--fraction", 0.1, "--kind", "stale-map", "--sigma", 1], "--sigma applies to --kind noisy-future only"),
    (["--fraction", 0.1, "--kind", "noisy-future", "--sigma", -1], "--sigma -1.0 [m] is not a positive number"),
    (["--fraction", 0.02, "--kind", "swap-future"], "too few for 'swap-future'"),
    (["--fraction", 0.1, "--kind", "noisy-future", "--seed", -1], "--seed -1 is not a non-negative integer"),
])
def test_bad_arguments_fail_in_one_line(src, tmp_path, args, message):
    r = invoke("corrupt", src, "--out", tmp_path / "x", "--seed", 0, *args, code=2)
    assert message in r.output and len(r.output.strip().splitlines()) == 1, r.output
    assert not (tmp_path / "x").exists() and not list(tmp_path.glob(".x.tmp-*"))


def test_store_without_train_split_or_already_corrupted_fails_in_one_line(src, tmp_path):
    val_only = write_store(tmp_path / "val", make_items(4, split="val"))
    r = invoke("corrupt", val_only, "--out", tmp_path / "x", "--fraction", 0.5, "--kind", "noisy-future",
               "--seed", 0, code=2)
    assert "no 'train' rows" in r.output and "manifest.parquet" in r.output and len(r.output.splitlines()) == 1
    _corrupt(src, tmp_path / "c", "noisy-future")
    r = invoke("corrupt", tmp_path / "c", "--out", tmp_path / "y", "--fraction", 0.5, "--kind", "noisy-future",
               "--seed", 0, code=2)
    assert "already has a 'corrupted' column" in r.output
    r = invoke("corrupt", src, "--out", tmp_path / "c", "--fraction", 0.5, "--kind", "noisy-future",
               "--seed", 0, code=2)
    assert "not empty" in r.output and len(r.output.splitlines()) == 1


def test_sumo_schema_is_kept_so_validation_still_re_simulates(sumo_store, tmp_path):
    from gradcurriculum.closedloop import ConstantVelocityPlanner, evaluate_scenarios, scenarios_from_store

    source = ScenarioStore(sumo_store)
    out, _ = _corrupt(sumo_store, tmp_path / "c", "reverse-turn", 0.25, 0)
    assert out.manifest["corrupted"].any(), "some SUMO training windows turn enough to be reversed"
    assert out.schema["sumo"] == source.schema["sumo"] and out.schema["sumo"]["simulations"]
    val = scenarios_from_store(tmp_path / "c", "val")
    assert [sc.scenario_id for sc in val] == source.manifest.loc[source.rows("val"), "scenario_id"].tolist()
    # Re-simulated from the kept schema: the loop checks the step-0 features against the stored rows.
    res = evaluate_scenarios(val[:1], ConstantVelocityPlanner(), "nonreactive", 0.5, progress=False)
    assert res.rows["scenario_id"].tolist() == [val[0].scenario_id]
