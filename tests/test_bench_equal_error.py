"""bench/bench_cache.py's equal-error figures: what cache2-aniso needs to reach
cache1's RMSE, read off the lower envelope of its runs (issue 4's targets are
stated this way, so a wrong interpolation would misreport them)."""

import importlib.util
import pathlib

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _load(name):
    """A bench/ script as a module (bench/ is not a package)."""
    spec = importlib.util.spec_from_file_location(name, ROOT / "bench" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def bench():
    return _load("bench_cache")


@pytest.fixture(scope="module")
def seeds():
    return _load("bench_seeds")


def _run(records, rmse, seconds=10.0):
    return {"method": "cache2-aniso", "records_total": records, "seconds": seconds,
            "errors": {"Combined": [0, 0, 1, rmse], "Volume": [0, 0, 1, rmse / 2]}}


def test_interpolates_log_log_on_the_envelope_and_skips_dominated_runs(bench):
    # records = 10 / rmse on the envelope: log-log interpolation is exact
    runs = [_run(10 / e, e) for e in (0.02, 0.01, 0.005)]
    # a run with more records than the 0.01 one and more error: dominated;
    # bracketing with it (by records order) would give another answer
    runs.append(_run(1500, 0.015))
    value, how = bench._needs(0.007, runs, "records_total")
    assert how == ""
    assert value == pytest.approx(10 / 0.007, rel=1e-9)
    value, _ = bench._needs(0.012, runs, "records_total")
    assert value == pytest.approx(10 / 0.012, rel=1e-9)
    # the volume key reads its own errors
    value, _ = bench._needs(0.0035, runs, "records_total", key="Volume")
    assert value == pytest.approx(5 / 0.0035, rel=1e-9)


def test_bounds_outside_the_runs(bench):
    runs = [_run(10 / e, e) for e in (0.02, 0.01)]
    # even the cheapest run is more accurate: it needs at most that
    assert bench._needs(0.05, runs, "records_total") == (500.0, "at most ")
    # no run is as accurate: nothing to report
    assert bench._needs(0.001, runs, "records_total") == (None, None)


def test_equal_error_stores_ratios_in_the_cache1_rows(bench):
    runs = [_run(10 / e, e, seconds=0.02 / e) for e in (0.02, 0.01)]
    cache1 = {"method": "cache1", "eps": [0.5, 1.5], "records_total": 4000, "seconds": 4.0,
              "errors": {"Combined": [0, 0, 1, 0.0125], "Volume": [0, 0, 1, 0.03]}}
    bench.equal_error(runs + [cache1], runs)
    q = cache1["equal_error"]
    assert q["aniso_records"] == pytest.approx(800)
    assert q["records_ratio"] == pytest.approx(0.2)
    assert q["aniso_seconds"] == pytest.approx(1.6)
    assert q["time_ratio"] == pytest.approx(0.4)
    # volume 0.03 is above every run's (0.01, 0.005): at most the cheapest
    assert cache1["equal_error_volume"]["records_bound"] == "at most "
    assert cache1["equal_error_volume"]["aniso_records"] == pytest.approx(500)


def test_seeds_summary_keeps_each_seeds_equal_error(bench, seeds):
    """bench/bench_seeds.py: per run the values of every seed, and per
    cache1 run the equal-error ratios of each seed (None where no
    cache2-aniso run reached its RMSE), each from that seed's own runs."""
    def cache1(records, rmse):
        return {"method": "cache1", "eps": [0.5, 1.5], "records_total": records, "seconds": 4.0,
                "errors": {"Combined": [0, 0, 1, rmse], "Volume": [0, 0, 1, rmse]}}
    rows = []
    for e1, n1 in ((0.0125, 4000), (0.001, 5000)):      # the second: out of reach
        runs = [dict(_run(10 / e, e, seconds=0.02 / e), eps=[e, 3 * e]) for e in (0.02, 0.01)]
        rows.append((f"seed {len(rows) + 1}", runs + [cache1(n1, e1)]))
    per_run, per_cache1 = seeds.summarise(rows, bench)
    assert per_run[("cache1", (0.5, 1.5))]["records"] == [4000, 5000]
    assert per_run[("cache2-aniso", (0.01, 0.03))]["rmse"] == [0.01, 0.01]
    first, second = per_cache1[(0.5, 1.5)]
    assert first["records_ratio"] == pytest.approx(0.2) and first["time_ratio"] == pytest.approx(0.4)
    assert second is None


def test_pooled_seeds_compare_expected_errors(bench, seeds):
    """bench_seeds.pooled: per run the mean records and seconds and the root
    of the mean square error over the seeds; equal error on the pooled rows
    then reads cache1's expected RMSE off cache2-aniso's pooled envelope."""
    def row(method, eps, records, rmse, seconds):
        return {"method": method, "eps": eps, "records_total": records, "seconds": seconds,
                "cpu_seconds": 2 * seconds,
                "errors": {"Combined": [rmse, 0.1, 1.0, rmse], "Volume": [rmse, 0.1, 1.0, rmse]}}
    s1 = [row("cache2-aniso", [0.5, 1.5], 100, 0.03, 10.0),
          row("cache2-aniso", [0.25, 0.75], 200, 0.01, 20.0),
          row("cache1", [0.5, 1.5], 1000, 0.02, 30.0),
          row("cache2-aniso", [1.0, 3.0], 50, 0.05, 5.0)]
    s2 = [row("cache2-aniso", [0.5, 1.5], 300, 0.04, 14.0),
          row("cache2-aniso", [0.25, 0.75], 400, 0.02, 24.0),
          row("cache1", [0.5, 1.5], 3000, 0.01, 50.0)]            # no eps 1 / 3: left out
    rows = seeds.pooled([("seed 1", s1), ("seed 2", s2)], bench)
    by = {(r["method"], tuple(r["eps"])): r for r in rows}
    assert set(by) == {("cache2-aniso", (0.5, 1.5)), ("cache2-aniso", (0.25, 0.75)),
                       ("cache1", (0.5, 1.5))}
    c1 = by["cache1", (0.5, 1.5)]
    assert c1["records_total"] == 2000 and c1["seconds"] == 40 and c1["cpu_seconds"] == 80
    assert c1["errors"]["Combined"][3] == pytest.approx(np.sqrt((0.02 ** 2 + 0.01 ** 2) / 2))
    a1, a2 = by["cache2-aniso", (0.5, 1.5)], by["cache2-aniso", (0.25, 0.75)]
    assert a1["errors"]["Combined"][0] == pytest.approx(np.sqrt((0.03 ** 2 + 0.04 ** 2) / 2))
    bench.equal_error(rows, [a1, a2])
    e1, e2, e = (a1["errors"]["Combined"][3], a2["errors"]["Combined"][3],
                 c1["errors"]["Combined"][3])
    t = np.log(e / e1) / np.log(e2 / e1)
    want = np.exp((1 - t) * np.log(200) + t * np.log(300))
    assert c1["equal_error"]["aniso_records"] == pytest.approx(want)
    assert c1["equal_error"]["records_ratio"] == pytest.approx(want / 2000)
    # the seeds' own rows are left as they were
    assert "equal_error" not in s1[2] and s1[2]["records_total"] == 1000


def test_seeds_runs_each_seed_with_its_own_json_against_one_reference(bench):
    argv = ["statues", "--full", "--seeds", "1,2", "--json=out/x.json", "--eps", "0.5,1.5"]
    one = bench.seed_argv(argv, 2, "out/x_seed2.json")
    assert one == ["statues", "--full", "--eps", "0.5,1.5", "--ref-seed", "1001",
                   "--seed", "2", "--json", "out/x_seed2.json"]
    # a --ref-seed given stays, and a --seed given is replaced
    argv = ["patio", "--seed", "7", "--ref-seed", "1002", "--seeds=3"]
    one = bench.seed_argv(argv, 3, "y_seed3.json", ref_seed=1002)
    assert one == ["patio", "--ref-seed", "1002", "--seed", "3", "--json", "y_seed3.json"]
