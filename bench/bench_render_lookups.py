"""The render's cache lookups at different chunk sizes and index floors:
the same render, one configuration after the other in one process, in
rounds (the machine's speed drifts, so each round is a fair comparison and
the rounds show the spread). A script, not a test: prints seconds.

    .venv/bin/python bench/bench_render_lookups.py patio --threads 2 \
        --configs 4096,262144 65536,262144 65536,0 --rounds 2

A configuration is CHUNK,FLOOR[,PLACING]: `RENDER_LOOKUP_CHUNK`, the
points per `interpolate` chunk and per index query, `RENDER_MIN_ENTRIES`,
the floor under the render index's entry budget, and placement's
`INDEX_CHUNK` (default: the current one); docs/cache.md §4. The default
settings are the fastest ones of the README (direct single scattering, 4
surface paths, stride 4); --paper uses the paper's cached single
scattering at ε 0.5 / 1.5 instead.
"""
import argparse
import pathlib
import time

import volcache.core.integrators.cached as cached
import volcache.core.placement as placement
from volcache.core.render import RenderSettings, render
from volcache.volcache_addon.cli import load_scene

ROOT = pathlib.Path(__file__).resolve().parent.parent


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scene", nargs="?", default="patio", help="a sample scene's name")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--scale", type=float, default=1.0, help="resolution scale (1: 400x300)")
    ap.add_argument("--configs", nargs="+", default=["4096,262144", "16384,262144", "65536,262144"])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--paper", action="store_true", help="cached single scattering, ε 0.5 / 1.5")
    a = ap.parse_args(argv)
    configs = [tuple(int(v) for v in c.split(",")) for c in a.configs]
    configs = [c if len(c) == 3 else c + (placement.INDEX_CHUNK,) for c in configs]
    scene = load_scene(str(ROOT / "sample_blends" / f"{a.scene}.blend"))
    if a.paper:
        kw = dict(eps_single=0.5, eps_multiple=1.5)
    else:
        kw = dict(single_scattering="direct", direct_samples=4, surface_paths=4, march_stride=4,
                  eps_single=0.25, eps_multiple=0.1)
    chunk0, floor0, place0 = (cached.RENDER_LOOKUP_CHUNK, cached.RENDER_MIN_ENTRIES,
                              placement.INDEX_CHUNK)
    try:
        for rnd in range(a.rounds):
            # alternate the order: the host's speed drifts within a round too
            for chunk, floor, place in (configs if rnd % 2 == 0 else configs[::-1]):
                cached.RENDER_LOOKUP_CHUNK = chunk
                cached.RENDER_MIN_ENTRIES = floor
                placement.INDEX_CHUNK = place
                s = RenderSettings(method="cache2-aniso", directions=256, spp=16, seed=1,
                                   threads=a.threads, resolution_scale=a.scale, **kw)
                t = time.perf_counter()
                st = render(scene, s).stats
                print(f"round {rnd}  chunk {chunk:6d}  floor {floor:7d}  placing's {place:6d}: "
                      f"{time.perf_counter() - t:6.2f} s  (placing {st['time_placing']:.2f}, "
                      f"rendering {st['time_rendering']:.2f})", flush=True)
    finally:
        cached.RENDER_LOOKUP_CHUNK, cached.RENDER_MIN_ENTRIES = chunk0, floor0
        placement.INDEX_CHUNK = place0
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
