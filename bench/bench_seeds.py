"""Equal error over seeds: bench_cache.py's JSONs of the same runs at several
`--seed`s, summarised (a script, not a test: prints figures).

    .venv/bin/python bench/bench_seeds.py bench/refs/bench_cache_equal_error_statues_seed*.json

One seed is one draw: on statues cache1's record count spread over
3,917-5,566 and its RMSE over 1.66-1.83e-2 across three seeds, enough to
flip which method is more accurate at a given threshold. For each JSON
this prints bench_cache's equal-error lines (what cache2-aniso needs at each
cache1 run's RMSE, off the lower envelope of its runs), then per run
(method and thresholds) the mean and range over the seeds of records,
wall-clock, CPU time and RMSE (less the reference's own), and per cache1
run the ratios seed by seed with their mean. Last, the same equal error on
the runs pooled over the seeds (`pooled`): what cache2-aniso needs to reach
cache1's expected error rather than one seed's draw of it.
"""

from __future__ import annotations

import argparse
import collections
import importlib.util
import json
import pathlib

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent


def _bench():
    spec = importlib.util.spec_from_file_location("bench_cache", HERE / "bench_cache.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def summarise(runs_by_seed, bench=None):
    """runs_by_seed: [(label, rows)] with rows as bench_cache writes them.
    Returns (per_run, per_cache1): per_run[(method, thresholds)] = {field:
    values over the seeds}; per_cache1[thresholds] = [equal_error dicts, one
    per seed where cache2-aniso reached its RMSE, None where not]."""
    bench = bench or _bench()
    per_run = collections.defaultdict(lambda: collections.defaultdict(list))
    per_cache1 = collections.defaultdict(list)
    for label, rows in runs_by_seed:
        rows = [dict(r) for r in rows if r["method"] in ("cache1", "cache2-aniso", "cache2-iso")]
        for r in rows:
            key = (r["method"], tuple(r["eps"]))
            per_run[key]["records"].append(r["records_total"])
            per_run[key]["seconds"].append(r["seconds"])
            per_run[key]["cpu_seconds"].append(r.get("cpu_seconds", np.nan))
            per_run[key]["rmse"].append(r["errors"]["Combined"][3])
        aniso = [r for r in rows if r["method"] == "cache2-aniso"]
        print(f"{label}:")
        bench.equal_error(rows, aniso)
        for r in rows:
            if r["method"] == "cache1":
                per_cache1[tuple(r["eps"])].append(r.get("equal_error"))
    return per_run, per_cache1


def pooled(runs_by_seed, bench=None):
    """One row per run present in every seed, averaged over the seeds:
    records, wall-clock and CPU seconds as means; each image's RMSE as the
    root of the mean square (less the reference's own, as the rows hold it),
    so that it estimates the run's expected error. A single seed's cache1 row
    is one draw of its error (on patio 8.9e-3 to 1.16e-2 over three seeds),
    and each seed's ratio inherits that draw; the pooled rows compare the
    expected errors. Returns the rows, in the first seed's order."""
    bench = bench or _bench()
    groups = collections.defaultdict(list)
    for _, rows in runs_by_seed:
        for r in rows:
            if r["method"] in ("cache1", "cache2-aniso", "cache2-iso"):
                groups[bench._label(r)].append(r)
    out = []
    for rs in groups.values():
        if len(rs) != len(runs_by_seed):
            continue
        row = dict(rs[0], records_total=float(np.mean([r["records_total"] for r in rs])),
                   seconds=float(np.mean([r["seconds"] for r in rs])),
                   seeds=len(rs))
        if all("cpu_seconds" in r for r in rs):
            row["cpu_seconds"] = float(np.mean([r["cpu_seconds"] for r in rs]))
        else:
            row.pop("cpu_seconds", None)
        row["errors"] = {}
        for key in rs[0]["errors"]:
            e = np.array([r["errors"][key] for r in rs], float)
            row["errors"][key] = [float(np.sqrt(np.mean(e[:, 0] ** 2))), float(e[:, 1].mean()),
                                  float(e[:, 2].mean()), float(np.sqrt(np.mean(e[:, 3] ** 2)))]
        for k in ("equal_error", "equal_error_volume"):
            row.pop(k, None)
        out.append(row)
    return out


def _span(v):
    v = np.asarray(v, float)
    return f"{np.nanmean(v):.4g} [{np.nanmin(v):.4g}-{np.nanmax(v):.4g}]"


def main(argv=None, bench=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("json", nargs="+", help="bench_cache.py --json files, one per seed")
    a = ap.parse_args(argv)
    runs = [(p, json.load(open(p))) for p in a.json]
    bench = bench or _bench()
    per_run, per_cache1 = summarise(runs, bench)
    print(f"\nover {len(runs)} seeds: mean [min-max]")
    for (method, eps), f in per_run.items():
        print(f"  {method} {eps[0]:g}/{eps[1]:g}: records {_span(f['records'])}, "
              f"{_span(f['seconds'])} s, CPU {_span(f['cpu_seconds'])} s, "
              f"RMSE {_span(f['rmse'])}")
    for eps, eqs in per_cache1.items():
        got = [q for q in eqs if q]
        print(f"  at cache1 tol {eps[0]:g}/{eps[1]:g}'s RMSE, seed by seed "
              f"(cache2-aniso as accurate in {len(got)} of {len(eqs)}):")
        for name in ("records_ratio", "time_ratio", "cpu_ratio"):
            vals = [q.get(name, np.nan) for q in got]
            if vals:
                print(f"    {name}: " + " / ".join(f"{v:.2f}" for v in vals)
                      + f", mean {np.nanmean(vals):.2f}")
    rows = pooled(runs, bench)
    if any(r["method"] == "cache1" for r in rows):
        print(f"\npooled over {len(runs)} seeds (mean records and seconds, RMSE the root of "
              f"the mean square):")
        bench.equal_error(rows, [r for r in rows if r["method"] == "cache2-aniso"])
    return 0


if __name__ == "__main__":
    main()
