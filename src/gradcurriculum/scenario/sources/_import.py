"""Shared directory-import loop for the recorded-data sources: a process pool, a progress
bar, ``skip_invalid`` reporting, and an atomic store write (nothing published on error)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from multiprocessing import Pool
from pathlib import Path

from tqdm import tqdm

from gradcurriculum.scenario.store import StoreWriter


@dataclass
class SourceImportReport:
    written: int  # scenarios (windows) written to the store
    files: int  # source files (or scenario directories) converted
    skipped: list[str] = field(default_factory=list)  # one message per skipped input: file, field, why


def run_import(
    inputs: Sequence,
    convert: Callable,  # picklable: input -> (list of (sample, meta), None) or (None, error message)
    out_dir: str | Path,
    error_cls: type[Exception],
    desc: str,
    skip_invalid: bool = False,
    workers: int = 1,
    overwrite: bool = False,
    progress: bool = True,
) -> SourceImportReport:
    skipped: list[str] = []
    files = 0
    with StoreWriter(out_dir, overwrite=overwrite) as writer:
        pool = Pool(workers) if workers > 1 and len(inputs) > 1 else None
        try:
            results = pool.imap(convert, inputs, chunksize=1) if pool else map(convert, inputs)
            for items, error in tqdm(results, total=len(inputs), desc=desc, disable=not progress):
                if error is not None:
                    if not skip_invalid:
                        raise error_cls(error)
                    skipped.append(error)
                    continue
                files += 1
                for sample, meta in items:
                    writer.add(sample, meta)
            if len(writer) == 0:
                raise error_cls(f"no scenario could be converted ({len(skipped)} inputs skipped); no store written")
        finally:
            if pool:
                pool.terminate()
    return SourceImportReport(written=len(writer), files=files, skipped=skipped)
