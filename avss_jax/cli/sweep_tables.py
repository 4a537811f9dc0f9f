"""The sweep's tables: `sweep.csv`, `sweep.parquet`, `summary.json` and `sweep_info.json`, written
to a temporary folder and moved in (`write_outputs`).
"""

from __future__ import annotations

import csv
import json
import os
import shutil

import numpy as np

from .common import write_toml
from .sweep_store import OUTPUTS, TMP_NAME


def _cells(a) -> list[str]:
    """A column's values as CSV cells: floats by `repr` (they round-trip; `nan`, `inf`), booleans
    as `true` / `false`, anything else by `str`; one conversion per column, not per cell."""
    a = np.asarray(a)
    if a.dtype == bool:
        return ["true" if v else "false" for v in a.tolist()]
    if a.dtype.kind == "f":
        return list(map(float.__repr__, a.astype(float).tolist()))
    return list(map(str, a.tolist()))


def write_csv(path: str, cols: dict, block: int = 4096) -> None:
    """The table as CSV, `block` rows at a time: converting every column to a Python list at once
    held ~7 million Python numbers for a 100k-scenario sweep, the peak of its memory."""
    names = list(cols)
    n = len(cols[names[0]]) if names else 0
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(names)
        for start in range(0, n, block):
            w.writerows(zip(*(_cells(cols[k][start : start + block]) for k in names)))


def write_parquet(path: str, cols: dict) -> None:
    # pyarrow (~0.1 s to import) loads only to write the table, not at the command's start-up
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table({n: np.asarray(v) for n, v in cols.items()}), path)


def write_outputs(out: str, cfg, plan, cols, summary, info, figures: bool) -> None:
    """The final files, written into `DIR/.avss-sweep-tmp/` and then moved in (`os.replace`
    per file; `figures/` replaced as a whole), so a kill leaves the old files or the new ones.
    Not `cli.AtomicDir`: that replaces the whole folder, and this one keeps its chunks."""
    tmp = os.path.join(out, TMP_NAME)
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    write_toml(os.path.join(tmp, "config.toml"), cfg)
    write_csv(os.path.join(tmp, "sweep.csv"), cols)
    write_parquet(os.path.join(tmp, "sweep.parquet"), cols)
    with open(os.path.join(tmp, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    with open(os.path.join(tmp, "sweep_info.json"), "w") as f:
        json.dump(info, f, indent=2)
    if figures:
        # matplotlib loads only to draw, not at the command's start-up
        from .plotting_sweep import write_sweep_figures

        write_sweep_figures(os.path.join(tmp, "figures"), plan, cols)
    for name in OUTPUTS:
        os.replace(os.path.join(tmp, name), os.path.join(out, name))
    if figures:
        old = os.path.join(out, "figures")
        if os.path.lexists(old):
            os.rename(old, os.path.join(tmp, "figures-old"))
        os.rename(os.path.join(tmp, "figures"), old)
    shutil.rmtree(tmp, ignore_errors=True)
