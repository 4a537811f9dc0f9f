"""`avss sweep CONFIG --out DIR`: run every controller of a config on every scenario of its
`[sweep]` (spec: `avss_jax.sweep`), chunk by chunk, resumably.

Writes into `DIR`:

- `chunks/chunk_NNNNN.npz`: each completed chunk, written atomically (temporary file, then
  `os.replace`) with the sweep's spec hash and its scenario values. A re-run reuses every chunk
  whose hash, index and values match and whose contents are complete; anything else (a chunk of
  another sweep, a truncated or corrupt file) is recomputed. `--fresh` discards them all.
- `sweep.csv`: one row per scenario and controller: `scenario`, the swept keys (named like
  `--set` keys), `controller`, every metric of `metrics.json` (same names) and `status` (its
  name). Floats are written with `repr` (they round-trip exactly; `--set key=VALUE` with the
  printed value reproduces the scenario), non-finite ones as `inf`/`nan`.
- `sweep.parquet`: the same table in Apache Parquet (pyarrow; columnar and compressed), for large
  sweeps: `pyarrow.parquet.read_table(path)`, `pandas.read_parquet(path)`, polars or DuckDB.
- `summary.json`: per controller, the worst case, percentiles and failure counts
  (`avss_jax.sweep.summarize`); `sweep_info.json`: devices, chunk timings and reuse.
- `config.toml`: the resolved config; `figures/`: heatmaps, distributions, side by side.

The table and summary depend only on the config: an interrupted sweep, re-run, gives files
identical to those of an uninterrupted one, on any number of devices.
"""

from __future__ import annotations

import csv
import glob
import json
import os
import sys
import time

import numpy as np

from .cli import AtomicDir, UserError, add_config_args, read_config, write_toml


def add_parser(subparsers):
    p = subparsers.add_parser(
        "sweep",
        help="run every controller on every scenario of the config's [sweep] (resumable)",
        description=__doc__.splitlines()[0],
    )
    add_config_args(
        p, "TOML config file with a [sweep] section", "results/sweep", "as for `avss run` (sweep.n=100 too)"
    )
    p.add_argument(
        "--chunk-size", type=int, default=None, help="scenarios per chunk (overrides sweep.chunk_size)"
    )
    p.add_argument(
        "--max-chunks",
        type=int,
        default=None,
        metavar="N",
        help="compute at most N new chunks, then stop (re-run to resume)",
    )
    p.add_argument("--fresh", action="store_true", help="discard stored chunks and start again")
    p.add_argument("--no-figures", action="store_true", help="skip the figures")
    return p


def _log(msg):
    print(f"[avss sweep] {msg}", file=sys.stderr, flush=True)


class ChunkStore:
    """The completed chunks of one sweep in `DIR/chunks`. File I/O only; the numbers come from
    `avss_jax.sweep.ChunkRunner`."""

    def __init__(self, folder: str, plan):
        self.folder = folder
        self.plan = plan

    def path(self, i: int) -> str:
        return os.path.join(self.folder, f"chunk_{i:05d}.npz")

    def prepare(self, fresh: bool) -> None:
        """Create the folder; discard chunks of another sweep (by the stored spec hash)."""
        os.makedirs(self.folder, exist_ok=True)
        spec = os.path.join(self.folder, "spec.json")
        old = None
        try:
            with open(spec) as f:
                old = json.load(f).get("spec_hash")
        except (OSError, ValueError, AttributeError):
            pass
        stale = sorted(glob.glob(os.path.join(self.folder, "chunk_*.npz")))
        if stale and (fresh or old != self.plan.spec_hash):
            why = "--fresh" if fresh else "they belong to another sweep"
            _log(f"discarding {len(stale)} stored chunks ({why})")
            for p in stale:
                os.remove(p)
        meta = {
            "spec_hash": self.plan.spec_hash,
            "n_scenarios": self.plan.n_scenarios,
            "n_chunks": self.plan.n_chunks,
            "chunk_size": self.plan.chunk_size,
            "keys": list(self.plan.keys),
            "controllers": list(self.plan.controllers),
        }
        _atomic_write(spec, json.dumps(meta, indent=2).encode())

    def load(self, i: int):
        """Chunk `i`'s host results if stored and trustworthy, else None (with the reason)."""
        path = self.path(i)
        if not os.path.exists(path):
            return None, None
        values = self.plan.chunk(i)
        m = values.shape[0]
        try:
            with open(path, "rb") as f, np.load(f, allow_pickle=False) as z:
                if str(z["spec_hash"]) != self.plan.spec_hash or int(z["index"]) != i:
                    return None, "another sweep"
                if not np.array_equal(z["values"], values):
                    return None, "different scenarios"
                names = [str(n) for n in z["metric_names"]]
                out = {}
                for c in self.plan.controllers:
                    out[c] = {}
                    for k in names:
                        a = z[f"{c}.{k}"]
                        if a.shape != (m,):
                            return None, f"{c}.{k} has shape {a.shape}, expected ({m},)"
                        out[c][k] = a
                return out, None
        except Exception as e:  # a truncated or corrupt file is recomputed, never trusted
            return None, f"unreadable ({type(e).__name__})"

    def save(self, i: int, values: np.ndarray, host: dict) -> None:
        names = list(next(iter(host.values())))
        arrays = {
            "spec_hash": np.array(self.plan.spec_hash),
            "index": np.array(i),
            "values": np.asarray(values),
            "metric_names": np.array(names),
        }
        for c, ms in host.items():
            for k, a in ms.items():
                arrays[f"{c}.{k}"] = np.asarray(a)
        path = self.path(i)
        tmp = f"{path}.{os.getpid()}.tmp"
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)


def _atomic_write(path: str, data: bytes) -> None:
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def _cell(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def write_csv(path: str, cols: dict) -> None:
    names = list(cols)
    lists = [cols[n].tolist() for n in names]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(names)
        for row in zip(*lists):
            w.writerow([_cell(v) for v in row])


def write_parquet(path: str, cols: dict) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table({n: np.asarray(v) for n, v in cols.items()}), path)


def _fmt_s(s: float) -> str:
    s = max(0.0, s)
    return f"{s:.0f}s" if s < 60 else f"{int(s // 60)}m{int(s % 60):02d}s"


def run(args) -> int:
    import jax

    from . import sweep as S

    cfg = read_config(args.config, args.set)
    if "sweep" not in cfg:
        raise UserError(f"{args.config}: no [sweep] section (see `avss_jax.sweep` for the format)")
    if args.chunk_size is not None and args.chunk_size < 1:
        raise UserError(f"--chunk-size: must be >= 1, got {args.chunk_size}")
    if args.max_chunks is not None and args.max_chunks < 0:
        raise UserError(f"--max-chunks: must be >= 0, got {args.max_chunks}")
    out = os.path.abspath(args.out)
    if os.path.exists(out) and not os.path.isdir(out):
        raise UserError(f"{args.out}: exists and is not a folder")
    plan = S.plan_sweep(cfg, args.chunk_size)
    runner = S.ChunkRunner(plan)
    writer = jax.process_index() == 0
    nc = len(plan.controllers)
    devs = runner.devices
    _log(
        f"{plan.n_scenarios} scenarios x {nc} controllers ({', '.join(plan.controllers)}) over "
        f"{', '.join(plan.keys)}; {plan.n_chunks} chunks of {plan.chunk_size} "
        f"(compiled shape {runner.shape}) on {len(devs)} {devs[0].platform} device(s)"
        + (f", {jax.process_count()} processes" if jax.process_count() > 1 else "")
    )
    store = ChunkStore(os.path.join(out, "chunks"), plan)
    if writer:
        store.prepare(args.fresh)
    results: dict[int, dict] = {}
    reused = computed = n_computed = 0
    timings = []
    t_start = time.perf_counter()
    stopped = False
    stored = [store.load(i) if writer else (None, None) for i in range(plan.n_chunks)]
    done = np.array([h is not None for h, _ in stored])
    if jax.process_count() > 1:
        # Every process must run the same chunks (they are collective): process 0, which owns
        # the files, decides.
        from jax.experimental import multihost_utils

        done = np.asarray(multihost_utils.broadcast_one_to_all(done))
    for i in range(plan.n_chunks):
        host, why = stored[i]
        if done[i]:
            if host is not None:
                results[i] = host
            reused += 1
            continue
        if why:
            _log(f"chunk {i + 1}/{plan.n_chunks}: stored file not trusted ({why}); recomputing")
        if args.max_chunks is not None and computed >= args.max_chunks:
            stopped = True
            break
        values = plan.chunk(i)
        m = values.shape[0]
        t0 = time.perf_counter()
        host = runner.host(runner(values), m)
        dt = time.perf_counter() - t0
        if writer:
            store.save(i, values, host)
        results[i] = host
        computed += 1
        n_computed += m
        timings.append(dt)
        fails = S.status_counts(host)
        left = max(0, plan.n_scenarios - (i + 1) * plan.chunk_size)
        rate = m / dt
        steady = timings[1:] or timings  # the first chunk includes compilation
        eta = left * (sum(steady) / len(steady)) / plan.chunk_size
        _log(
            f"chunk {i + 1}/{plan.n_chunks}: {m} scenarios x {nc} in {dt:.2f} s "
            f"({rate:.1f} scenarios/s, {rate * nc:.1f} runs/s)"
            + (" incl. compile" if computed == 1 else "")
            + f"; failed runs {sum(fails.values())}; ETA {_fmt_s(eta)}"
        )
    if reused:
        _log(f"reused {reused} stored chunk(s) of this sweep")
    if stopped or (writer and len(results) < plan.n_chunks):
        _log(
            f"stopped after {computed} new chunk(s) (--max-chunks): {len(results)}/{plan.n_chunks} "
            f"done; re-run the same command to resume"
        )
        return 0
    if not writer:
        return 0
    cols = S.assemble(plan, [results[i] for i in range(plan.n_chunks)])
    summary = S.summarize(plan, cols)
    wall = time.perf_counter() - t_start
    info = {
        "devices": [str(d) for d in devs],
        "n_devices": len(devs),
        "process_count": jax.process_count(),
        "chunks_computed": computed,
        "chunks_reused": reused,
        "compiled_chunk_shape": runner.shape,
        "chunk_seconds": timings,
        "wall_s": wall,
        "runs_per_s": n_computed * nc / sum(timings) if timings else None,
    }
    with AtomicDir(out) as tmp:
        write_toml(os.path.join(tmp, "config.toml"), cfg)
        write_csv(os.path.join(tmp, "sweep.csv"), cols)
        write_parquet(os.path.join(tmp, "sweep.parquet"), cols)
        with open(os.path.join(tmp, "summary.json"), "w") as f:
            json.dump(summary, f, indent=2)
        with open(os.path.join(tmp, "sweep_info.json"), "w") as f:
            json.dump(info, f, indent=2)
        if not args.no_figures:
            from .plotting_sweep import write_sweep_figures

            write_sweep_figures(os.path.join(tmp, "figures"), plan, cols)
    for name, d in summary["controllers"].items():
        j = d["metrics"]["J"]
        worst = "n/a" if j.get("worst") is None else f"{j['worst']:.4g}"
        p50 = "n/a" if "p50" not in j else f"{j['p50']:.4g}"
        fails = ", ".join(f"{k} {v}" for k, v in d["failures"].items() if v) or "none"
        _log(
            f"{name:>12s}: J median {p50}, worst {worst}; meets requirements "
            f"{d['n_meets_requirements']}/{d['n']}; failures: {fails}"
        )
    print(f"[avss sweep] wrote {args.out}/ (sweep.csv, sweep.parquet, summary.json, figures/)")
    return 0
