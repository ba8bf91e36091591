import numpy as np
import pytest

from gradcurriculum.training.data import EpochSampler, EpochWeights, epoch_order, rank_share
from gradcurriculum.training.weighting import TableWeighting, UniformWeighting, Weighting, check_weights, weight_summary


def test_protocol_and_uniform():
    w = UniformWeighting("sampling")
    assert isinstance(w, Weighting) and w.mechanism == "sampling"
    np.testing.assert_array_equal(w.weights(np.array(["a", "b"]), 1), [1.0, 1.0])
    with pytest.raises(ValueError, match="mechanism"):
        UniformWeighting("both")


def test_summary_and_n_eff():
    s = weight_summary(np.ones(10))
    assert s["n_eff"] == pytest.approx(10) and s["n_eff_frac"] == pytest.approx(1.0)
    s = weight_summary(np.array([1.0, 1.0, 2.0, 4.0]))
    assert s["n_eff"] == pytest.approx(64 / 22) and (s["w_min"], s["w_max"], s["w_mean"]) == (1.0, 4.0, 2.0)


def test_bad_weights_are_rejected():
    for bad, msg in [(np.array([1.0, np.nan]), "NaN"), (np.array([1.0, -1.0]), ">= 0"), (np.zeros(2), "zero"),
                     (np.ones(3), "shape")]:
        with pytest.raises(ValueError, match=msg):
            check_weights(bad, 2)
    with pytest.raises(KeyError, match="no weight"):
        TableWeighting({"a": 1.0}).weights(np.array(["a", "b"]), 1)


def test_order_is_seeded_by_seed_and_epoch_only():
    a = epoch_order(50, seed=3, epoch=2)
    np.testing.assert_array_equal(a, epoch_order(50, seed=3, epoch=2))
    assert sorted(a) == list(range(50))  # loss mechanism: each scenario once
    assert not np.array_equal(a, epoch_order(50, seed=4, epoch=2))
    assert not np.array_equal(a, epoch_order(50, seed=3, epoch=3))
    # the weights never change the loss-mechanism order (seed pairing across weightings)
    np.testing.assert_array_equal(a, epoch_order(50, 3, 2, "loss", weights=np.arange(50.0)))


def test_sampling_draws_in_proportion_to_the_weights():
    w = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    draws = np.concatenate([epoch_order(5, seed=0, epoch=e, mechanism="sampling", weights=w) for e in range(1, 8001)])
    freq = np.bincount(draws, minlength=5) / len(draws)  # 40,000 draws
    assert freq[0] == 0.0  # a zero weight is never drawn
    np.testing.assert_allclose(freq, w / w.sum(), atol=0.01)
    # same seed, same uniforms: sampling with uniform weights is reproducible
    np.testing.assert_array_equal(epoch_order(5, 1, 1, "sampling"), epoch_order(5, 1, 1, "sampling"))


def test_rank_split_covers_every_position_once_plus_padding():
    order = epoch_order(11, 0, 1)
    shares = [rank_share(order, r, 3) for r in range(3)]
    assert {len(s) for s in shares} == {4}  # equal lengths, or DDP hangs
    assert set(np.concatenate(shares)) == set(range(11))
    # rank r of a global batch of 3 x b = positions of a single-device batch of 3b
    np.testing.assert_array_equal(np.sort(np.concatenate([s[:2] for s in shares])), np.sort(order[:6]))


def test_sampler_reads_the_epoch_and_weights(small_store):
    from gradcurriculum.scenario.store import ScenarioStore

    store = ScenarioStore(small_store[0])
    rows = store.rows("train")
    ids = store.scenario_ids[rows]
    table = {s: (0.0 if i == 0 else 1.0) for i, s in enumerate(ids)}
    ew = EpochWeights(TableWeighting(table, "sampling"), store, rows)
    epoch = [1]
    sampler = EpochSampler(len(rows), 5, "sampling", ew, current_epoch=lambda: epoch[0])
    first = list(sampler)
    epoch[0] = 2
    second = list(sampler)
    assert first != second and 0 not in first + second and len(first) == len(rows)
    assert ew.row_weights(2)[rows[0]] == 0.0 and ew.row_weights(2)[store.rows("val")].sum() == 0
