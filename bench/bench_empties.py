"""Creating and clearing record Empties under the bpy module.

    .venv/bin/python bench/bench_empties.py [--counts 1000 5000 10000]

For each count N: seconds to show N Empties per cache (single and multiple,
2N objects, `records_view.show_records`), to show them again (re-use), and to
clear both caches (`records_view.clear_records`), in an empty scene; and, as
the peer, Blender's own `bpy.data.batch_remove` of 2N plain Empties made with
`bpy.data.objects.new`, so the clear figure can be read against what Blender
itself costs for that many deletions.
"""

import argparse
import os
import sys
import tempfile
import time

os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="volcache-bench-"))

import numpy as np


def records(n, rng):
    from volcache.core.records import Records
    q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q *= np.sign(np.linalg.det(q))[:, None, None]
    return Records(position=rng.normal(size=(n, 3)), L=np.ones((n, 3)),
                   grad=np.zeros((n, 3, 3)), hess=np.zeros((n, 3, 3, 3)),
                   axes=q, radii=rng.uniform(0.05, 0.5, (n, 3)))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", type=int, nargs="+", default=[1000, 5000, 10000])
    a = ap.parse_args()
    import bpy
    from volcache.volcache_addon import records_view as rv
    rng = np.random.default_rng(0)
    print(f"{'per cache':>9} {'show':>8} {'again':>8} {'clear':>8} | {'Blender new+remove 2N':>22}")
    for n in a.counts:
        bpy.ops.wm.read_homefile(use_empty=True)
        sc = bpy.context.scene
        recs = {k: records(n, rng) for k in ("single", "multiple")}
        t = time.perf_counter()
        for k, r in recs.items():
            rv.show_records(sc, k, r, n)
        t_show = time.perf_counter() - t
        t = time.perf_counter()
        for k, r in recs.items():
            rv.show_records(sc, k, r, n)
        t_again = time.perf_counter() - t
        t = time.perf_counter()
        removed = rv.clear_records()
        t_clear = time.perf_counter() - t
        assert removed == 2 * n, removed
        bpy.ops.wm.read_homefile(use_empty=True)
        objs = [bpy.data.objects.new(f"E{i}", None) for i in range(2 * n)]
        for o in objs:
            bpy.context.scene.collection.objects.link(o)
        t = time.perf_counter()
        bpy.data.batch_remove(objs)
        t_peer = time.perf_counter() - t
        print(f"{n:>9} {t_show:8.2f} {t_again:8.2f} {t_clear:8.2f} | {t_peer:22.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
