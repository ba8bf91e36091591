"""Tag-mix benchmark: which rule-based scenario types a store's windows show (issue 15, "Scenario types").

    python benchmarks/bench_tags.py --store data/sumo [--store DIR2 ...] [--crosstab] [--json OUT]

For each store it tags every row with ``gradcurriculum.scenario.tags`` (rules read only from
the stored ego-frame arrays, so recorded imports and SUMO stores are tagged alike) and
prints one markdown table: per tag, the count and share of windows whose primary type it is
(the first true tag in priority order; the shares sum to 100 %), then the count and share of
windows that meet the rule at all (multi-label; these sum to more than 100 %). ``--crosstab``
adds, per store, the manifest's own scenario_type against the primary type: for an import the
source's label (nuPlan's scenario type, ScenarioNet's, or "unknown"), where a source's intent and
the window's behaviour disagree; a SUMO store's scenario_type is the primary type tagged when it was
made, so there the two differ only where the rules changed since. ``--json`` writes every count
(and the tagging speed) atomically.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import pandas as pd

from gradcurriculum.io import write_json_atomic
from gradcurriculum.scenario.store import ScenarioStore
from gradcurriculum.scenario.tags import TAGS, store_tags


def measure(name: str, store: ScenarioStore) -> dict:
    t0 = time.perf_counter()
    df = store_tags(store)
    seconds = time.perf_counter() - t0
    n = len(df)
    primary = df["primary_type"].value_counts()
    return {"name": name, "path": str(store.root), "num_scenarios": n, "seconds": seconds,
            "windows_per_s": n / seconds if seconds > 0 else float("nan"),
            "primary": {t: int(primary.get(t, 0)) for t in TAGS},
            "multi": {t: int(df[t].sum()) for t in TAGS},
            "crosstab": pd.crosstab(df["scenario_type"], df["primary_type"])}


def share(count: int, n: int) -> str:
    return f"{count} ({100.0 * count / n:.1f} %)" if n else "0"


def mix_table(results: list[dict]) -> str:
    head = "| tag | " + " | ".join(f"{r['name']} primary | {r['name']} any" for r in results) + " |"
    lines = [head, "|---" * (2 * len(results) + 1) + "|"]
    for t in TAGS:
        cells = [f"{share(r['primary'][t], r['num_scenarios'])} | {share(r['multi'][t], r['num_scenarios'])}"
                 for r in results]
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def crosstab_table(r: dict) -> str:
    ct = r["crosstab"]
    lines = [f"| {r['name']}: manifest scenario_type | n | primary types (count) |", "|---|---|---|"]
    for label, row in ct.iterrows():
        row = row[row > 0].sort_values(ascending=False)
        lines.append(f"| {label} | {int(row.sum())} | " + ", ".join(f"{t} {int(c)}" for t, c in row.items()) + " |")
    return "\n".join(lines)


def unique_names(paths: list[Path]) -> list[str]:
    """Directory names, with the parent added where two stores share one."""
    names = [p.name or str(p) for p in paths]
    return [f"{p.parent.name}/{p.name}" if names.count(n) > 1 else n for p, n in zip(paths, names)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description="Rule-based scenario-type mix of scenario stores: primary type and multi-label counts.",
        epilog="Rules and thresholds: src/gradcurriculum/scenario/tags.py. "
               "Example: python benchmarks/bench_tags.py --store data/sumo --crosstab")
    ap.add_argument("--store", type=Path, action="append", default=[],
                    help="a scenario store directory (repeat for several); all its rows are tagged")
    ap.add_argument("--crosstab", action="store_true",
                    help="also show each store's manifest scenario_type against the primary type")
    ap.add_argument("--json", type=Path, default=None, help="write every count here (atomically)")
    args = ap.parse_args(argv)
    if not args.store:
        ap.error("nothing to tag: pass --store DIR (repeat for several)")
    for p in args.store:
        if not p.is_dir():
            ap.error(f"--store {p}: not a directory")

    results = [measure(name, ScenarioStore(p)) for name, p in zip(unique_names(args.store), args.store)]
    for r in results:
        print(f"{r['name']}: {r['path']}, {r['num_scenarios']} windows, tagged in {r['seconds']:.2f} s "
              f"({r['windows_per_s']:.0f} windows/s)")
    print("\nprimary = the first true tag in priority order (sums to 100 %); any = windows meeting the rule "
          "(multi-label)\n")
    print(mix_table(results))
    if args.crosstab:
        for r in results:
            print("\n" + crosstab_table(r))
    if args.json:
        write_json_atomic(args.json, {
            "benchmark": "tags",
            "tags": {t: tag.rule for t, tag in TAGS.items()},
            "stores": [{**{k: v for k, v in r.items() if k != "crosstab"},
                        "crosstab": {str(label): {str(t): int(c) for t, c in row.items() if c}
                                     for label, row in r["crosstab"].iterrows()}} for r in results],
        })
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
