"""Run every benchmark, print one table, write `benchmarks/results.json`.

    python -m benchmarks.run --quick

Modules that other workloads live in (`bench_sweep`, `bench_grad`, `bench_lm`) are run when they
exist and import cleanly; otherwise the table says why they were skipped. Each module exposes
`run(quick: bool) -> dict` with optional keys `rows` (table rows `(workload, metric, value,
note)`), `targets` (`{"name", "value", "target", "met"}`) and `raw`.
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import json
import os
import platform
import sys
import time
import traceback

MODULES = [
    "bench_sweep_vs_numba",
    "bench_numba",
    "profile_isa",
    "bench_trajectory",
    "bench_batch",
    "bench_sweep",
    "bench_grad",
    "bench_lm",
    "bench_compile",
    "bench_startup",
    "bench_npc",
]
OWN = {"bench_trajectory", "bench_batch", "bench_compile"}


def _machine() -> dict:
    import jax

    info = {
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "processor": platform.processor(),
        "cpu_count": os.cpu_count(),
        "jax_devices": [str(d) for d in jax.devices()],
        "load_avg_start": os.getloadavg(),
    }
    try:
        with open("/proc/cpuinfo") as f:
            names = [ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")]
        info["cpu_model"] = names[0] if names else None
    except OSError:
        pass
    vers = {}
    for mod in ("jax", "jaxlib", "equinox", "diffrax", "optax", "numpy", "scipy"):
        try:
            vers[mod] = importlib.import_module(mod).__version__
        except Exception:
            vers[mod] = None
    return {"machine": info, "versions": vers}


def _fmt_rows(rows) -> str:
    widths = [max(len(str(r[i])) for r in rows) for i in range(3)]
    lines = []
    for r in rows:
        cells = [str(r[i]).ljust(widths[i]) for i in range(3)]
        lines.append("  ".join(cells) + "  " + (str(r[3]) if len(r) > 3 else ""))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats and sizes (< ~8 min)")
    ap.add_argument("--only", nargs="*", help="module names to run (default: all)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results.json"))
    ap.add_argument(
        "--merge",
        action="store_true",
        help="with --only: replace those workloads (and their targets) in the existing --out, "
        "keep the others; each merged workload records its own date and load",
    )
    args = ap.parse_args(argv)
    results = {
        "command": "python -m benchmarks.run" + (" --quick" if args.quick else ""),
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        **_machine(),
        "workloads": {},
        "targets": [],
    }
    if args.merge and os.path.exists(args.out):
        with open(args.out) as f:
            old = json.load(f)
        rerun = set(args.only or MODULES)
        drop = {
            t["name"] for n, w in old.get("workloads", {}).items() if n in rerun for t in w.get("targets", [])
        }
        kept = {n: w for n, w in old.get("workloads", {}).items() if n not in rerun}
        targets = [t for t in old.get("targets", []) if t["name"] not in drop]
        cmd = results["command"]
        results = dict(old, workloads=kept, targets=targets)
        results.setdefault("merged", []).append(
            {
                "command": cmd + " --merge --only " + " ".join(args.only or MODULES),
                "date": datetime.datetime.now().isoformat(timespec="seconds"),
                "load_avg_start": os.getloadavg(),
            }
        )
    rows = [("workload", "metric", "value", "note")]
    t_all = time.perf_counter()
    for name in args.only or MODULES:
        try:
            mod = importlib.import_module(f"benchmarks.{name}")
        except ModuleNotFoundError as e:
            if e.name == f"benchmarks.{name}":
                rows.append((name, "skipped", "-", "module not present"))
                results["workloads"][name] = {"skipped": "module not present"}
                continue
            rows.append((name, "skipped", "-", f"import failed: {e}"))
            results["workloads"][name] = {"skipped": f"import failed: {e!r}"}
            continue
        except Exception as e:
            rows.append((name, "skipped", "-", f"import failed: {e!r}"))
            results["workloads"][name] = {"skipped": f"import failed: {e!r}"}
            continue
        if not hasattr(mod, "run"):
            rows.append((name, "skipped", "-", "no run(quick) function"))
            continue
        t0 = time.perf_counter()
        print(f"[benchmarks] running {name} ...", file=sys.stderr, flush=True)
        try:
            out = mod.run(quick=args.quick)
        except Exception as e:
            if name in OWN:
                raise
            rows.append((name, "failed", "-", repr(e)[:200]))
            results["workloads"][name] = {"failed": traceback.format_exc()[-3000:]}
            continue
        wall = time.perf_counter() - t0
        out = dict(out) if isinstance(out, dict) else {"raw": out}
        rows += [tuple(r) for r in out.get("rows", [])] or [(name, "done", f"{wall:.0f} s", "")]
        results["targets"] += list(out.get("targets", []))
        out["wall_s"] = wall
        if args.merge:
            out["date"] = datetime.datetime.now().isoformat(timespec="seconds")
            out["load_avg_end"] = os.getloadavg()
        results["workloads"][name] = out
        order = {n: i for i, n in enumerate(MODULES)}  # the table's order, merged or not
        results["workloads"] = dict(sorted(results["workloads"].items(), key=lambda kv: order.get(kv[0], 99)))
        _write(args.out, results)  # partial results survive an interrupted run
    results["headline"] = headline(results)
    if args.merge:
        results["merged"][-1]["wall_s"] = time.perf_counter() - t_all
        results["merged"][-1]["load_avg_end"] = os.getloadavg()
    else:
        results["total_wall_s"] = time.perf_counter() - t_all
        results["machine"]["load_avg_end"] = os.getloadavg()
    print(_fmt_rows(rows))
    print()
    trows = [("target", "value", "goal", "met")] + [
        (t["name"], f"{t['value']:.4g}", f"{t['target']:.4g}", "yes" if t["met"] else "NO")
        for t in results["targets"]
    ]
    print(_fmt_rows(trows))
    print(f"\ntotal {results['total_wall_s']:.0f} s; wrote {args.out}")
    _write(args.out, results)
    return 0


def headline(results: dict) -> dict | None:
    """The headline ratio: `avss sweep` against the Numba peer on the same scenarios, steady and
    end to end, per controller (`bench_sweep_vs_numba`); None when it did not run."""
    raw = results.get("workloads", {}).get("bench_sweep_vs_numba", {}).get("raw", {})
    if "pid" not in raw:
        return None
    out = {"what": "avss sweep scenarios/s over the Numba prange peer's, same scenarios, same cores"}
    for name in ("pid", "fbl"):
        s, e = raw[name]["steady_per_s"], raw[name]["end_to_end_per_s"]
        out[name] = {
            "steady_x": s["sweep"] / s["numba"],
            "end_to_end_x": e["sweep"] / e["numba"],
            "steady_per_s": s,
            "n": raw[name]["n"],
            "devices": raw[name]["n_devices"],
        }
    out["pid"]["equal_J_max_abs_diff"] = raw["pid"]["dJ_max"]
    return out


def _write(path, results):
    with open(path, "w") as f:
        json.dump(results, f, indent=1, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))


if __name__ == "__main__":
    raise SystemExit(main())
