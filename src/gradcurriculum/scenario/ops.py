"""Derived stores: re-split, merge and filter. Field bytes are copied unchanged, every manifest
column (extra ones included) is kept, and the result is published atomically (``store.write_rows_of``).

A derived store gets its own content hash (the hash covers ids, splits and field bytes), so
scores and grids computed on the source are never silently reused on it. A corrupted store's
``corrupted`` column and schema block (``scenario/corrupt.py``) are kept, its counts recounted.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from gradcurriculum.scenario.contract import MANIFEST_COLUMNS, SPLITS
from gradcurriculum.scenario.corrupt import carried_corruption
from gradcurriculum.scenario.splits import SplitError, SplitSpec
from gradcurriculum.scenario.store import CORRUPTED_COLUMN, ScenarioStore, StoreError, write_rows_of

MERGED_FROM = "merged_from"  # manifest column of a merged store: the input store of each row


def _source(store: ScenarioStore) -> dict:
    return {"path": str(store.root), "content_hash": store.content_hash, "num_scenarios": len(store)}


def split_store(src: str | Path, out: str | Path, spec: SplitSpec, overwrite: bool = False) -> Path:
    """A copy of ``src`` whose split column is reassigned by ``spec`` (``scenario.splits``)."""
    store = ScenarioStore(src)
    derived = {"op": "split", "sources": [_source(store)],
               "split": {"val_fraction": spec.val_fraction, "by": spec.by, "seed": spec.seed}}
    try:
        return write_rows_of(out, [(store, store.rows())], store.manifest.copy(), overwrite, split=spec,
                             extra_schema={"derived": derived, **carried_corruption([store])})
    except SplitError as e:
        raise StoreError(f"{store.root}: {e}") from e


def merge_stores(srcs: Sequence[str | Path], out: str | Path, overwrite: bool = False) -> Path:
    """One store holding every row of ``srcs`` in order; column ``merged_from`` names each row's input.

    Every readable store has the contract's fields (the reader checks each shape and dtype
    and names the store that differs), so the schemas agree; ids must be unique across inputs.
    Extra columns missing from an input are NA there; a column whose type differs between
    inputs is kept as strings.
    """
    if len(srcs) < 2:
        raise StoreError(f"merge needs at least two stores, got {len(srcs)}")
    stores = [ScenarioStore(s) for s in srcs]
    first_of: dict[str, Path] = {}
    for store in stores:
        for sid in store.scenario_ids:
            if sid in first_of:
                raise StoreError(f"scenario_id {sid!r} is in both {first_of[sid]} and {store.root}; ids must be unique")
            first_of[sid] = store.root
    frames = []
    corrupted = any(CORRUPTED_COLUMN in s.manifest.columns for s in stores)
    for store in stores:
        m = store.manifest.copy()
        m[MERGED_FROM] = str(store.root)
        if corrupted and CORRUPTED_COLUMN not in m.columns:  # a store never corrupted has no corrupted rows
            m[CORRUPTED_COLUMN] = False
        frames.append(m)
    extra = [c for c in dict.fromkeys(c for m in frames for c in m.columns) if c not in MANIFEST_COLUMNS]
    for col in extra:
        dtypes = {str(m[col].dtype) for m in frames if col in m.columns}
        if len(dtypes) > 1:
            for m in frames:
                if col in m.columns:
                    m[col] = m[col].astype("string")
    manifest = pd.concat(frames, ignore_index=True)
    derived = {"op": "merge", "sources": [_source(s) for s in stores]}
    return write_rows_of(out, [(s, s.rows()) for s in stores], manifest, overwrite,
                         extra_schema={"derived": derived, **carried_corruption(stores)})


def filter_rows(store: ScenarioStore, types: Sequence[str] | None = None, split: str | None = None,
                limit: int | None = None) -> np.ndarray:
    """Rows (store order) of the given scenario types and split, at most the first ``limit``."""
    m = store.manifest
    keep = np.ones(len(store), dtype=bool)
    if types:
        unknown = sorted(set(types) - set(m["scenario_type"].astype(str)))
        if unknown:
            raise StoreError(f"{store.root}: no scenario of type(s) {', '.join(unknown)} in column 'scenario_type'")
        keep &= m["scenario_type"].isin(list(types)).to_numpy()
    if split is not None:
        if split not in SPLITS:
            raise StoreError(f"split {split!r} is not one of {', '.join(SPLITS)}")
        keep &= (m["split"] == split).to_numpy(dtype=bool, na_value=False)
    rows = np.flatnonzero(keep)
    if limit is not None:
        if limit < 1:
            raise StoreError(f"limit must be >= 1, got {limit}")
        rows = rows[:limit]
    if len(rows) == 0:
        raise StoreError(f"{store.root}: no scenario matches (types={types}, split={split}); no store written")
    return rows


def filter_store(src: str | Path, out: str | Path, types: Sequence[str] | None = None, split: str | None = None,
                 limit: int | None = None, overwrite: bool = False) -> Path:
    """A subset of ``src`` (see ``filter_rows``), in store order."""
    store = ScenarioStore(src)
    rows = filter_rows(store, types, split, limit)
    derived = {"op": "filter", "sources": [_source(store)],
               "filter": {"types": list(types) if types else None, "split": split, "limit": limit}}
    return write_rows_of(out, [(store, rows)], store.manifest.iloc[rows].copy(), overwrite,
                         extra_schema={"derived": derived, **carried_corruption([store])})
