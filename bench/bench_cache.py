"""The cache methods, our path tracer and Cycles against a converged Cycles
reference, per sample scene: the paper's comparison table.

    .venv/bin/python bench/bench_cache.py                       # 100x75 (25%), all scenes
    .venv/bin/python bench/bench_cache.py statues patio --full  # 400x300, as the README's table
    .venv/bin/python bench/bench_cache.py statues --eps 0.25,0.75 0.1,0.3 --tol 0.5,1.5
    .venv/bin/python bench/bench_cache.py statues patio --full --methods none --curve 8,16,32,64
    .venv/bin/python bench/bench_cache.py --plot-json A.json B.json --readme   # redraw, merge
    .venv/bin/python bench/bench_cache.py statues --full --methods cache2-aniso,cache1 \
        --eps 0.5,1.5 0.25,0.75 --no-equal-time --seeds 1,2,3 --json bench/refs/eq.json
        # once per seed (eq_seed1.json ...), all against the one reference of
        # seed 1001, then bench_seeds.py's equal error seed by seed, the means
        # and the runs pooled over the seeds

For each scene:
1. the reference: Cycles (CPU, box filter of one pixel, no denoising,
   adaptive sampling or clamping: tests/conftest.py's conventions) at
   --ref-spp, as two halves of different seeds, kept under bench/refs/ (git
   ignores it) keyed by scene, resolution, spp and seed and re-used; the
   difference of the halves estimates the reference's own error, printed;
2. one row per run: method | eps or tol (single, multiple) | seconds
   (placing + rendering) | records (single/multiple) | RMSE | relMSE | mean
   ratio, of Combined and of the volume light (our VolumeSingle +
   VolumeMultiple against Cycles' Volume Direct + Volume Indirect passes:
   what the caches replace; the cache methods path-trace surfaces at --spp),
   and per layer (VolumeSingle against Volume Direct, VolumeMultiple against
   Volume Indirect: a bias of one cache shows there first) where the stored
   reference has them (--refresh-ref renders an older one anew);
   runs: cache2-aniso and cache2-iso at each --eps pair (integrated errors in
   units of (diagonal / 10)^3, core/placement.py), cache1 at each --tol pair
   (Jarosz 2008: R = tol L / |grad L|);
3. Cycles given the wall time of each cache2-aniso and cache1 run
   (`cycles.time_limit`, wall-clock measured around it too), and with
   --pt-equal-time our path tracer given the same time (`time_budget`);
   with --curve T1,T2,... both at each of those times too (the error-time
   curves; `--methods none` runs only these);
4. equal error: the records and seconds cache2-aniso needs to reach each
   cache1 run's Combined RMSE, on the lower envelope of its runs (a run
   counts only if no cheaper one has less error; log-log between the two
   that bracket the RMSE, "at most" the cheapest when even it has less
   error, nothing when none is as accurate), and their ratios to cache1's
   (the paper's targets: <= 0.6x records, <= 0.7x time); the same on the
   volume light's RMSE (both methods path-trace the surfaces alike, so
   their noise is a floor of Combined's that neither cache can go below);
   and the RMSE ratio of each cache2-aniso run to Cycles at equal time
   (target <= 0.5);
5. with --readme, the tables (and 4.'s ratios) replace the block between
   README.md's bench_cache markers;
6. with matplotlib (requirements-dev.txt), figures in docs/figures/:
   cache_error_time_<scene>.png (Combined RMSE against seconds, every
   method) and cache_records_<scene>.png (top views of the records of the
   first cache2-aniso and cache1 runs, single and multiple scattering: each
   record's valid region projected on the ground plane).

RMSE is over all pixels and the RGB channels; relMSE = mean((x - r)^2 /
(r^2 + (0.01 m)^2)) with m the reference's mean (the 0.01 m keeps black
pixels from dominating); mean ratio = image mean / reference mean;
RMSE-ref = sqrt(RMSE^2 - e^2) with e the reference's own error, the
estimate of the error against the true image that the ratios, the equal-error
interpolation and the figure use. Rows are
also written as JSON (--json). Timings are wall-clock with --threads threads
for every renderer on whatever else the machine is doing; the cache runs
also keep their CPU seconds (all threads, `cpu_seconds`) and the share of
the machine's time its host stole meanwhile (`steal`, from /proc/stat), and
4.'s time ratio is printed on both: with the steal of a busy host (up to
half the time here) the wall-clock of the same work varies by 40% between
runs minutes apart, its CPU time by about 10%.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import pathlib
import sys
import tempfile
import time

os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="volcache-bench-"))

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
SAMPLES = ROOT / "sample_blends"
REFS = HERE / "refs"
# where placing's time goes (placement.PlacementStats), kept in each row
PLACEMENT_FIELDS = ("time_estimating", "time_regions", "time_coverage", "estimated_full",
                    "estimated_single", "coverage_queries", "estimator_rays")
FIGURES = ROOT / "docs" / "figures"
SCENES = ("fog_box", "statues", "patio", "world_fog")
KEYS = ("Combined", "Volume")
# per volume layer against Cycles' passes (single = Volume Direct, multiple =
# Volume Indirect): in references made since they were added
LAYER_KEYS = ("VolumeSingle", "VolumeMultiple")


def _near_arg(text):
    """--near-light: a length >= 0, or 'auto' (None), as the CLI parses it."""
    _importable()
    from volcache.volcache_addon.cli import _length_or_auto
    return _length_or_auto(text)


def _importable():
    try:
        import volcache  # noqa: F401
    except ImportError:
        sys.path.insert(0, str(ROOT.parent))


def _import():
    _importable()
    from volcache.core.render import RenderSettings, render
    from volcache.volcache_addon.blend_io import load_blend
    # import everything a render will use now: `render` imports its
    # integrators on first use, and a run of an hour must not pick up source
    # edited after it started
    import volcache.core.integrators.cached  # noqa: F401
    import volcache.core.integrators.path_tracer  # noqa: F401
    import volcache.core.estimator  # noqa: F401
    return RenderSettings, render, load_blend


def _ours(layers):
    return {"Combined": layers["Combined"][..., :3].astype(np.float64),
            "Volume": (layers["VolumeSingle"] + layers["VolumeMultiple"]).astype(np.float64),
            **{k: layers[k].astype(np.float64) for k in LAYER_KEYS}}


def _read_cycles_exr(path):
    """Combined RGB and Volume Direct + Indirect of a Cycles multilayer EXR
    (Blender 5 writes one part per pass: read them all)."""
    import OpenEXR
    ch = {}
    with OpenEXR.File(str(path)) as f:
        for p in f.parts:
            for name, c in p.channels.items():
                ch[name.split(".", 1)[-1]] = np.asarray(c.pixels, np.float64)
    direct, indirect = ch["Volume Direct"][..., :3], ch["Volume Indirect"][..., :3]
    return {"Combined": ch["Combined"][..., :3], "Volume": direct + indirect,
            "VolumeSingle": direct, "VolumeMultiple": indirect}


def cycles(blend, scale, threads, seed, spp=None, time_limit=None):
    """One Cycles render of `blend` (the reference conventions); returns
    (images, wall seconds)."""
    import bpy
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    sc, vl = bpy.context.scene, bpy.context.view_layer
    sc.render.engine = "CYCLES"
    sc.render.resolution_percentage = int(round(100 * scale))
    c = sc.cycles
    c.device, c.seed = "CPU", seed
    c.use_denoising = c.use_adaptive_sampling = False
    c.sample_clamp_direct = c.sample_clamp_indirect = 0
    c.pixel_filter_type, c.filter_width = "BOX", 1.0
    if time_limit is not None:
        c.samples, c.time_limit = 1 << 24, float(time_limit)
    else:
        c.samples, c.time_limit = int(spp), 0.0
    if threads:
        sc.render.threads_mode, sc.render.threads = "FIXED", threads
    vl.cycles.use_pass_volume_direct = vl.cycles.use_pass_volume_indirect = True
    ims = sc.render.image_settings
    ims.media_type = "MULTI_LAYER_IMAGE"
    ims.file_format, ims.color_depth = "OPEN_EXR_MULTILAYER", "32"
    with tempfile.TemporaryDirectory() as tmp:
        sc.render.filepath = os.path.join(tmp, "cycles.exr")
        t = time.perf_counter()
        bpy.ops.render.render(write_still=True)
        sec = time.perf_counter() - t
        return _read_cycles_exr(sc.render.filepath), sec


def reference(name, scale, spp, seed, threads, refresh=False):
    """Cycles at `spp` as two halves of spp/2 with seeds `seed`, `seed + 1`,
    cached on disk: {key: (half a, half b)}, seconds. References stored
    before the per-layer keys existed give KEYS only (refresh: render anew)."""
    blend = SAMPLES / f"{name}.blend"
    path = REFS / f"{name}_{int(round(100 * scale))}pct_cycles{spp}spp_seed{seed}.npz"
    if path.exists() and not refresh:
        z = np.load(path)
        return ({k: (z[k + "_a"], z[k + "_b"]) for k in KEYS + LAYER_KEYS if k + "_a" in z},
                float(z["seconds"]))
    halves, sec = [], 0.0
    for k in (0, 1):
        img, s = cycles(blend, scale, threads, seed + k, spp=spp // 2)
        halves.append(img)
        sec += s
    REFS.mkdir(exist_ok=True)
    np.savez_compressed(path, seconds=sec,
                        **{f"{k}_{h}": halves[i][k] for k in KEYS + LAYER_KEYS
                           for i, h in enumerate("ab")})
    return {k: (halves[0][k], halves[1][k]) for k in KEYS + LAYER_KEYS}, sec


def _cpu_stat():
    """(steal, total) jiffies of the machine from /proc/stat (None elsewhere):
    the share of time a virtual machine's host gave to others, which slows
    wall-clock without showing in this process's CPU seconds."""
    try:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    return (v[7] if len(v) > 7 else 0), sum(v[:8])


def _steal_since(a):
    b = _cpu_stat()
    if a is None or b is None or b[1] <= a[1]:
        return None
    return (b[0] - a[0]) / (b[1] - a[1])


def errors(img, ref, floor=0.0):
    """(RMSE, relMSE, mean ratio, RMSE less the reference's own error): the
    reference's noise adds its variance to the mean square error of anything
    independent of it, so sqrt(RMSE^2 - floor^2) estimates the error against
    the true image; the ratios below use it."""
    x, r = img.astype(np.float64), ref.astype(np.float64)
    m = r.mean()
    mse = float(np.mean((x - r) ** 2))
    relmse = float(np.mean((x - r) ** 2 / (r * r + (0.01 * m) ** 2)))
    return (float(np.sqrt(mse)), relmse, float(x.mean() / m),
            float(np.sqrt(max(mse - floor * floor, 0.0))))


def _needs(rmse, runs, field, key="Combined"):
    """What cache2-aniso needs (`field`: records or seconds) to reach RMSE
    `rmse` of image `key`: on the lower envelope of its runs (each run kept
    only if no run cheaper in `field` has less error), log-log between the
    two envelope runs that bracket `rmse`. Returns (value, "") there,
    (cheapest value, "at most ") when even the cheapest run has less error,
    or (None, None) when no run is as accurate."""
    pts, best = [], np.inf
    for v, e in sorted((r[field], r["errors"][key][3]) for r in runs):
        if e < best:
            pts.append((e, v))
            best = e
    if not pts or rmse < pts[-1][0]:
        return None, None
    if rmse >= pts[0][0]:
        return pts[0][1], "at most "
    for (e0, v0), (e1, v1) in zip(pts, pts[1:]):
        if e1 <= rmse <= e0:
            t = (np.log(rmse) - np.log(e0)) / (np.log(e1) - np.log(e0))
            return float(np.exp((1 - t) * np.log(v0) + t * np.log(v1))), ""


def equal_error(rows, aniso):
    """What cache2-aniso needs to reach each cache1 row's RMSE (`_needs`):
    printed, and stored in the cache1 rows as `equal_error` (Combined, the
    target) and `equal_error_volume` (the volume light alone: both methods
    path-trace the surfaces alike, so Combined has a floor of surface noise
    that tight thresholds of either cache cannot go below)."""
    for key, field in (("Combined", "equal_error"), ("Volume", "equal_error_volume")):
        what = "RMSE" if key == "Combined" else "volume RMSE"
        for r1 in (r for r in rows if r["method"] == "cache1"):
            e1 = r1["errors"][key][3]
            n2, how = _needs(e1, aniso, "records_total", key)
            s2, how_s = _needs(e1, aniso, "seconds", key)
            if n2 is None or s2 is None:
                span = ", ".join(f"{r['errors'][key][3]:.2e}" for r in aniso)
                print(f"  {_label(r1)} {what} {e1:.2e}: no cache2-aniso run is as accurate "
                      f"({span})")
                continue
            r1[field] = dict(aniso_records=n2, aniso_seconds=s2, records_bound=how,
                             seconds_bound=how_s, records_ratio=n2 / r1["records_total"],
                             time_ratio=s2 / r1["seconds"])
            cpu = ""
            if all("cpu_seconds" in r for r in aniso + [r1]):
                # CPU seconds: the same work costs the same whatever else the
                # machine's host runs, which wall-clock between runs does not
                c2, how_c = _needs(e1, aniso, "cpu_seconds", key)
                r1[field].update(aniso_cpu_seconds=c2, cpu_bound=how_c,
                                 cpu_ratio=c2 / r1["cpu_seconds"])
                cpu = (f"; CPU {how_c}{c2:.0f} s ({c2 / r1['cpu_seconds']:.2f}x its "
                       f"{r1['cpu_seconds']:.0f} s)")
            print(f"  at {_label(r1)}'s {what} {e1:.2e}: cache2-aniso needs {how}{n2:.0f} "
                  f"records ({n2 / r1['records_total']:.2f}x its {r1['records_total']:.0f}) and "
                  f"{how_s}{s2:.0f} s ({s2 / r1['seconds']:.2f}x its {r1['seconds']:.0f} s){cpu}")


def _label(row):
    if row["method"] in ("cycles", "pt"):
        if "curve" in row:
            return f"{row['method']} {row['curve']:g} s"
        return f"{row['method']} = time of {row['equal_time_to']}"
    kind = "tol" if row["method"] == "cache1" else "eps"
    q = f" ratio<={row['max_ratio']:g}" if row.get("max_ratio") is not None else ""
    if row.get("spp", 16) != 16:
        q += f" {row['spp']}spp"
    if (row.get("march_stride") or 1) > 1:
        q += f" stride={row['march_stride']}"
    if row.get("single_scattering") == "direct":
        q += f" direct={row['direct_samples']}"
    elif row.get("single_scattering") == "auto":
        q += f" auto={row['direct_samples']}"
    if row.get("cache_bounces") is False:
        q += " no-cache-bounces"
    if (row.get("surface_paths") or 1) > 1:
        q += f" surface-paths={row['surface_paths']}"
    if row.get("near_light") and row.get("single_scattering") != "direct":
        q += f" near={row['near_light']:.2g}" + ("(auto)" if row.get("near_light_auto") else "")
    if row.get("radius_max"):
        q += f" rmax={row['radius_max']:g}"
    if row.get("light_clip") not in (None, 1.0):
        q += f" clip={row['light_clip']:g}"
    if row.get("emitter_cv") and row.get("method", "").startswith("cache2"):
        q += " cv"      # the earlier control variate (JSONs before the outline fill)
    if row.get("outline_fill") and row.get("method", "").startswith("cache2"):
        q += " fill"    # cache1 has no proxy: the option does nothing there
    if row.get("error_floor") is not None:
        q += f" floor={row['error_floor']:g}"
    if row.get("multiple_gradient") not in (None, 1.0):   # rows before it: 1
        q += f" mgrad={row['multiple_gradient']:g}"
    return f"{row['method']} {kind}={row['eps'][0]:g},{row['eps'][1]:g}{q}"


README_BEGIN = "<!-- bench_cache.py --readme: begin -->"
README_END = "<!-- bench_cache.py --readme: end -->"


def markdown(rows, command):
    """The comparison as Markdown tables, one per scene (the paper's layout)."""
    out = [f"Measured with `{command}` on {rows[0]['threads']} threads "
           f"({time.strftime('%Y-%m-%d')}). RMSE of Combined against Cycles at "
           f"{rows[0]['reference']['spp']} spp, less the reference's own noise; "
           f"volume = the volume light passes.", ""]
    for name in dict.fromkeys(r["scene"] for r in rows):
        rs = [r for r in rows if r["scene"] == name and "curve" not in r]
        if not rs:
            continue
        ref = rs[0]["reference"]
        out += [f"**{name}** {rs[0]['width']}x{rs[0]['height']} (reference noise "
                f"{ref['own_rmse']['Combined']:.1e})", "",
                "| method | seconds (placing + rendering) | records single / multiple | RMSE | "
                "relMSE | mean ratio | volume RMSE |", "|---|---|---|---|---|---|---|"]
        for r in rs:
            e, v = r["errors"]["Combined"], r["errors"]["Volume"]
            if "records" in r:
                sec = f"{r['seconds']:.0f} ({r['placing']:.0f} + {r['rendering']:.0f})"
                rec = f"{r['records']['single']} / {r['records']['multiple']}"
            else:
                sec = f"{r['seconds']:.0f}" + (f" ({r['spp']} spp)" if r.get("spp") else "")
                rec = "-"
            out.append(f"| {_label(r)} | {sec} | {rec} | {e[3]:.2e} | {e[1]:.2e} | {e[2]:.3f} | "
                       f"{v[3]:.2e} |")
        notes = []
        for r in rs:
            for field, what in (("equal_error", "RMSE"), ("equal_error_volume", "volume RMSE")):
                q = r.get(field)
                if q:
                    notes.append(f"at {_label(r)}'s {what} cache2-aniso needs "
                                 f"{q.get('records_bound', '')}{q['aniso_records']:.0f} records "
                                 f"({q['records_ratio']:.2f}x) and {q.get('seconds_bound', '')}"
                                 f"{q['aniso_seconds']:.0f} s ({q['time_ratio']:.2f}x)")
            if "rmse_ratio_to_cycles_equal_time" in r:
                notes.append(f"{_label(r)}: {r['rmse_ratio_to_cycles_equal_time']:.2f}x the RMSE "
                             f"of Cycles at equal time")
        out += [""] + [f"- {n}" for n in notes] + [""]
    return "\n".join(out)


def write_readme(text, path=ROOT / "README.md"):
    """Replace the block between the README's bench_cache markers."""
    doc = path.read_text()
    a, b = doc.find(README_BEGIN), doc.find(README_END)
    if a < 0 or b < a:
        print(f"(README.md has no {README_BEGIN} ... {README_END} block: not written)")
        return
    path.write_text(doc[:a + len(README_BEGIN)] + "\n" + text + "\n" + doc[b:])
    print("README.md: comparison table written")


def figures(name, rows, records):
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.collections import EllipseCollection
    except ImportError:
        print("(matplotlib not installed: no figures; pip install -r requirements-dev.txt)")
        return
    FIGURES.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 4.2))
    def series(r):   # the direct single scattering is a method of its own here
        return r["method"] + (" direct" if r.get("single_scattering") == "direct" else "")

    for method, style in (("cycles", "k--o"), ("pt", "k:s"), ("cache1", "C0-^"),
                          ("cache2-iso", "C1-v"), ("cache2-aniso", "C3-D"),
                          ("cache2-aniso direct", "C2-*")):
        pts = sorted((r["seconds"], r["errors"]["Combined"][3]) for r in rows
                     if series(r) == method)
        if pts:
            ax.loglog(*zip(*pts), style, label=method)
    ax.set_xlabel("seconds (wall clock)")
    ax.set_ylabel("RMSE of Combined (less the reference's own)")
    ax.set_title(f"{name}: error against time")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(FIGURES / f"cache_error_time_{name}.png", dpi=110)
    plt.close(fig)

    if not records:
        return
    fig, axes = plt.subplots(len(records), 2, figsize=(9, 4.3 * len(records)), squeeze=False)
    for row_i, (label, recs) in enumerate(records):
        for col, cache in enumerate(("single", "multiple")):
            ax = axes[row_i, col]
            r = recs[cache]
            n = len(r.radii)
            if n:
                # the orthographic shadow of the ellipsoid {x: x^T M^-1 x <= 1},
                # M = A diag(r^2) A^T, on the ground plane is the ellipse of
                # M's upper-left 2x2 block
                M = np.einsum("nij,nj,nkj->nik", r.axes, r.radii ** 2, r.axes)[:, :2, :2]
                w, v = np.linalg.eigh(M)
                w = np.sqrt(np.maximum(w, 0))
                ang = np.degrees(np.arctan2(v[:, 1, 1], v[:, 0, 1]))
                ec = EllipseCollection(2 * w[:, 1], 2 * w[:, 0], ang, units="xy",
                                       offsets=r.position[:, :2], offset_transform=ax.transData,
                                       facecolors="none", edgecolors="C3", linewidths=0.3,
                                       alpha=0.35)
                ax.add_collection(ec)
                ax.plot(r.position[:, 0], r.position[:, 1], ",", color="k")
                ax.autoscale_view()
            ax.set_aspect("equal")
            ax.set_title(f"{label}: {cache} scattering, {n} records", fontsize=9)
    fig.tight_layout()
    fig.savefig(FIGURES / f"cache_records_{name}.png", dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenes", nargs="*", default=list(SCENES), help=f"of {', '.join(SCENES)}")
    ap.add_argument("--full", action="store_true", help="400x300 instead of 100x75")
    ap.add_argument("--scale", type=float, default=None, help="resolution scale (default 0.25)")
    ap.add_argument("--eps", nargs="+", default=["0.25,0.75", "0.1,0.3"],
                    help="cache2 eps_single,eps_multiple pairs (default: the add-on's 0.25,0.75 and 0.1,0.3)")
    ap.add_argument("--tol", nargs="*", default=["0.5,1.5"],
                    help="cache1 tolerance pairs (default 0.5,1.5; Jarosz 2008's 0.25,0.75 "
                         "places tens of thousands of records)")
    ap.add_argument("--methods", default="cache2-aniso,cache2-iso,cache1")
    ap.add_argument("--iso-eps", type=int, default=1,
                    help="cache2-iso at only the first N --eps pairs (default 1)")
    ap.add_argument("--spp", type=int, default=16, help="samples per pixel of the cache runs")
    ap.add_argument("--directions", type=int, default=256, help="directions per record")
    ap.add_argument("--march-stride", type=int, default=None,
                    help="the cache runs' march stride (core/integrators/cached.py; default: "
                         "the renderer's)")
    ap.add_argument("--ref-spp", type=int, default=1024, help="Cycles reference spp")
    ap.add_argument("--single-scattering", choices=("cache", "auto", "direct"), default="cache",
                    help="the cache runs' single scattering (RenderSettings): cached (the "
                         "paper's comparison, this bench's default, sun lights cached too), "
                         "auto (the renderer's default: sun lights sampled along the camera "
                         "rays) or direct (every light sampled along them)")
    ap.add_argument("--direct-samples", type=int, default=None,
                    help="light samples per camera ray for the lights sampled along it")
    ap.add_argument("--no-cache-bounces", dest="cache_bounces", action="store_false",
                    help="the cache runs path-trace the fog of surfaces' bounce rays "
                         "(RenderSettings.cache_bounces off)")
    ap.add_argument("--surface-paths", type=int, default=1,
                    help="the cache runs' tracer paths per camera sample that reaches a "
                         "surface (RenderSettings.surface_paths)")
    ap.add_argument("--refresh-ref", action="store_true",
                    help="render the Cycles reference anew (e.g. to add the per-layer passes "
                         "to one stored before they were kept)")
    ap.add_argument("--no-equal-time", action="store_true",
                    help="skip Cycles at the cache runs' times (e.g. for --max-ratio studies)")
    ap.add_argument("--pt-equal-time", action="store_true",
                    help="also our path tracer at the time of each cache2-aniso and cache1 run")
    ap.add_argument("--curve", default="",
                    help="comma-separated seconds: Cycles and our path tracer at each, for the "
                         "error-time curves (e.g. 8,16,32,64)")
    ap.add_argument("--plot-json", nargs="*", default=None,
                    help="only redraw the error-time figures from these JSON files of earlier "
                         "runs (merged), no rendering")
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument("--readme", action="store_true",
                    help="write the tables into README.md between its bench_cache markers")
    ap.add_argument("--max-ratio", type=float, nargs="+", default=[None],
                    help="cache2-aniso's axis-ratio cap(s): one run per value and --eps pair "
                         "(default: the renderer's 10)")
    ap.add_argument("--near-light", type=_near_arg, default=None,
                    help="single cache: NEE instead of records this close to a light, in "
                         "metres, or 'auto' (per lamp, core/light_shell.py; the default, as "
                         "RenderSettings.near_light's; 0: off, as in the runs before "
                         "docs/cache.md §14)")
    ap.add_argument("--multiple-gradient", type=float, default=None,
                    help="the multiple cache's gradient factor (RenderSettings."
                         "multiple_gradient; default: the renderer's 0.5; 1: the paper's, "
                         "as in the runs before docs/cache.md §7 item 9)")
    ap.add_argument("--error-floor", type=float, default=None,
                    help="the metric's luminance floor, a fraction of the cache's mean "
                         "(RenderSettings.error_floor; default 0.05)")
    ap.add_argument("--light-clip", type=float, default=None,
                    help="single cache: a region reaches at most this fraction of its "
                         "distance to a light (RenderSettings.light_clip; default 1)")
    ap.add_argument("--outline-fill", action="store_true",
                    help="cache2: the emitters' share the proxy drops at their outlines, "
                         "in area measure (RenderSettings.outline_fill, docs/cache.md §13; "
                         "default off)")
    ap.add_argument("--radius-max", type=float, default=None,
                    help="both caches' largest record radius, in metres (RenderSettings."
                         "radius_max; default: a tenth of the scene's diagonal)")
    ap.add_argument("--repeat", type=int, default=1,
                    help="run the cache runs N times, round after round (A B A B: this host's "
                         "speed drifts), and keep each run's fastest wall-clock and CPU time; "
                         "records and errors are the same in every round (a fixed seed); "
                         "equal-time peers run in the first round only")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--seeds", default=None,
                    help="comma-separated seeds: the whole run once per seed (each against "
                         "--ref-seed's reference, default 1001), each seed's rows in "
                         "JSON_seedN.json, then bench_seeds.py's summary over them")
    ap.add_argument("--ref-seed", type=int, default=None,
                    help="the Cycles reference's seed (default 1000 + --seed); runs of "
                         "several --seed against one reference set it to 1001")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--json", default=str(REFS / "bench_cache_last.json"),
                    help="also write the rows here (default under bench/refs/)")
    args = ap.parse_args(argv)
    if args.seeds:
        return _over_seeds(args, sys.argv[1:] if argv is None else list(argv))
    scale = args.scale or (1.0 if args.full else 0.25)
    if args.plot_json is not None:
        rows = []
        for p in args.plot_json:
            rows_p = json.load(open(p))
            rows += rows_p
            for name in dict.fromkeys(r["scene"] for r in rows_p):   # within one run
                mine = [r for r in rows_p if r["scene"] == name and "errors" in r]
                aniso = [r for r in mine if r["method"] == "cache2-aniso"]
                aniso = [r for r in aniso if r.get("max_ratio") == aniso[0].get("max_ratio")]
                if aniso and any(r["method"] == "cache1" for r in mine):
                    print(f"{pathlib.Path(p).name}, {name}: equal error")
                    equal_error(mine, aniso)
        for name in dict.fromkeys(r["scene"] for r in rows) if not args.no_figures else ():
            figures(name, [r for r in rows if r["scene"] == name], [])
        if args.readme:
            write_readme(markdown(rows, "bench/bench_cache.py " + " ".join(
                argv if argv is not None else sys.argv[1:])))
        return 0
    curve = [float(v) for v in args.curve.split(",") if v]
    settings_cls, render, load_blend = _import()
    eps = [tuple(float(v) for v in e.split(",")) for e in args.eps]
    tol = [tuple(float(v) for v in e.split(",")) for e in args.tol]
    methods = [m for m in args.methods.split(",") if m and m != "none"]
    runs = []
    for i, e in enumerate(eps):
        for m in methods:
            if m == "cache2-aniso":
                runs += [(m, e, q) for q in args.max_ratio]
            elif m == "cache2-iso" and i < args.iso_eps:
                runs.append((m, e, None))
    if "cache1" in methods:
        runs += [("cache1", t, None) for t in tol]
    rows = []

    def dump():
        if args.json:
            pathlib.Path(args.json).parent.mkdir(exist_ok=True)
            with open(args.json, "w") as f:
                json.dump(rows, f, indent=1)

    for name in args.scenes:
        ref_seed = 1000 + args.seed if args.ref_seed is None else args.ref_seed
        halves, rsec = reference(name, scale, args.ref_spp, ref_seed, args.threads,
                                 refresh=args.refresh_ref)
        ref = {k: 0.5 * (a + b) for k, (a, b) in halves.items()}
        ref_rmse = {k: float(np.sqrt(np.mean((a - b) ** 2)) / 2) for k, (a, b) in halves.items()}
        scene = load_blend(str(SAMPLES / f"{name}.blend"))
        H, W = ref["Combined"].shape[:2]
        print(f"\n{name} {W}x{H}: reference Cycles {args.ref_spp} spp ({rsec:.0f} s), its own "
              f"RMSE ~{ref_rmse['Combined']:.1e} (volume ~{ref_rmse['Volume']:.1e}), mean "
              f"{ref['Combined'].mean():.4g}", flush=True)
        layers = all(k in ref for k in LAYER_KEYS)
        print(f"{'method':<34} {'seconds':>16} {'records s/m':>13} {'RMSE':>9} {'RMSE-ref':>9} "
              f"{'relMSE':>9} {'mean':>6} | volume: {'RMSE':>9} {'RMSE-ref':>9} {'relMSE':>9} "
              f"{'mean':>6}" + (f" | single: {'RMSE-ref':>9} {'mean':>6} | multiple: "
                                f"{'RMSE-ref':>9} {'mean':>6}" if layers else
                                "   (reference without the per-layer passes: --refresh-ref)"),
              flush=True)

        def measure(imgs):
            return {k: errors(imgs[k], ref[k], ref_rmse[k]) for k in ref}

        def cols(e):
            out = (f"{e['Combined'][0]:9.2e} {e['Combined'][3]:9.2e} {e['Combined'][1]:9.2e} "
                   f"{e['Combined'][2]:6.3f} | {e['Volume'][0]:9.2e} {e['Volume'][3]:9.2e} "
                   f"{e['Volume'][1]:9.2e} {e['Volume'][2]:6.3f}")
            for k in LAYER_KEYS if layers else ():
                out += f" | {'':8}{e[k][3]:9.2e} {e[k][2]:6.3f}"
            return out

        base = dict(scene=name, width=W, height=H, threads=args.threads,
                    reference=dict(renderer="cycles", spp=args.ref_spp, seed=ref_seed,
                                   seconds=rsec, own_rmse=ref_rmse))
        scene_rows, records, seen = [], [], set()
        def peers(sec, with_pt, **tag):
            """Cycles (time_limit) and, with_pt, our path tracer (time_budget)
            given `sec` seconds; their rows carry `tag`."""
            img, csec = cycles(SAMPLES / f"{name}.blend", scale, args.threads, args.seed,
                               time_limit=sec)
            out = [dict(base, method="cycles", seconds=csec, errors=measure(img), **tag)]
            if with_pt:
                t = time.perf_counter()
                p = render(scene, settings_cls(method="pt", time_budget=sec, seed=args.seed,
                                               threads=args.threads, resolution_scale=scale))
                out.append(dict(base, method="pt", seconds=time.perf_counter() - t,
                                spp=p.stats["spp"], errors=measure(_ours(p.layers)), **tag))
            for row in out:
                rows.append(row)
                scene_rows.append(row)
                spp = f"({row['spp']:5d} spp)" if "spp" in row else ""
                print(f"{_label(row):<34} {row['seconds']:7.1f} {spp:<13} {'':>13} "
                      f"{cols(row['errors'])}", flush=True)
            dump()

        done = {}    # (method, eps, max_ratio) -> its row, for --repeat's later rounds
        for rnd, (method, (es, em), max_ratio) in ((i // len(runs), r) for i, r in
                                                     enumerate(runs * max(1, args.repeat))):
            extra = {} if max_ratio is None else {"max_ratio": max_ratio}
            if args.march_stride is not None:
                extra["march_stride"] = args.march_stride
            extra["single_scattering"] = args.single_scattering
            if args.direct_samples is not None:
                extra["direct_samples"] = args.direct_samples
            extra["cache_bounces"] = args.cache_bounces
            extra["surface_paths"] = args.surface_paths
            extra["near_light"] = args.near_light
            if args.radius_max is not None:
                extra["radius_max"] = args.radius_max
            if args.error_floor is not None:
                extra["error_floor"] = args.error_floor
            if args.multiple_gradient is not None:
                extra["multiple_gradient"] = args.multiple_gradient
            if args.light_clip is not None:
                extra["light_clip"] = args.light_clip
            if args.outline_fill:
                extra["outline_fill"] = True
            s = settings_cls(method=method, spp=args.spp, seed=args.seed, threads=args.threads,
                             resolution_scale=scale, directions=args.directions,
                             eps_single=es, eps_multiple=em, **extra)
            t, c, st0 = time.perf_counter(), time.process_time(), _cpu_stat()
            r = render(scene, s)
            sec, cpu = time.perf_counter() - t, time.process_time() - c
            steal = _steal_since(st0)
            st = r.stats
            key = (method, es, em, max_ratio)
            if key in done:     # a later round: the same records and errors, new seconds
                first = done[key]
                if st["records"] != first["records"]:
                    print(f"  (round {rnd + 1} placed {st['records']}, not {first['records']}: "
                          "the runs are not the same work)", flush=True)
                first["seconds_all"].append(sec)
                first["cpu_seconds_all"].append(cpu)
                first["seconds"] = min(first["seconds_all"])
                first["cpu_seconds"] = min(first["cpu_seconds_all"])
                print(f"{_label(first):<34} {sec:7.1f} (round {rnd + 1}; fastest "
                      f"{first['seconds']:.1f} s, CPU {cpu:.0f} s, fastest "
                      f"{first['cpu_seconds']:.0f} s" + (f", steal {100 * steal:.0f}%" if steal
                                                        else "") + ")", flush=True)
                dump()
                continue
            row = dict(base, method=method, eps=[es, em], spp=args.spp, max_ratio=max_ratio,
                       march_stride=st["march_stride"],
                       single_scattering=s.single_scattering, direct_samples=s.direct_samples,
                       cache_bounces=s.cache_bounces, surface_paths=s.surface_paths,
                       near_light=st.get("near_light"), near_light_auto=s.near_light is None,
                       radius_max=args.radius_max,
                       error_floor=args.error_floor, light_clip=s.light_clip,
                       outline_fill=s.outline_fill, multiple_gradient=s.multiple_gradient,
                       directions=args.directions, seconds=sec, cpu_seconds=cpu, steal=steal,
                       placing=st["time_placing"],
                       rendering=st["time_rendering"], records=st["records"],
                       records_total=sum(st["records"].values()),
                       cache_queries=st["cache_queries"], errors=measure(_ours(r.layers)),
                       placement={k: st["placement"][k] for k in PLACEMENT_FIELDS})
            if args.repeat > 1:
                row.update(seconds_all=[sec], cpu_seconds_all=[cpu])
            done[key] = row
            rows.append(row)
            scene_rows.append(row)
            if method in ("cache2-aniso", "cache1") and method not in seen:
                seen.add(method)   # the top views show each method's first run
                records.append((_label(row), r.records))
            print(f"{_label(row):<34} {sec:7.1f} ({st['time_placing']:5.1f}+"
                  f"{st['time_rendering']:5.1f}) {st['records']['single']:6d}/"
                  f"{st['records']['multiple']:<6d} {cols(row['errors'])}"
                  + (f" | CPU {cpu:.0f} s" + (f", steal {100 * steal:.0f}%" if steal else "")),
                  flush=True)
            dump()
            if (args.no_equal_time or method not in ("cache2-aniso", "cache1")
                    or (method == "cache2-aniso" and max_ratio != args.max_ratio[0])):
                continue   # equal-time peers for the main runs only
            peers(sec, args.pt_equal_time, equal_time_to=_label(row))

        for sec in curve:
            peers(sec, True, curve=sec)

        aniso = [r for r in scene_rows if r["method"] == "cache2-aniso"
                 and r["max_ratio"] == args.max_ratio[0]]
        print(f"{name}: equal error and equal time (targets: records <= 0.6x, time <= 0.7x "
              f"of cache1 at its RMSE; RMSE <= 0.5x Cycles at equal time)")
        equal_error(scene_rows, aniso)
        for r2 in aniso:
            c = next((r for r in scene_rows if r["method"] == "cycles"
                      and r["equal_time_to"] == _label(r2)), None)
            if c is not None and c["errors"]["Combined"][3] <= 0:
                print(f"  {_label(r2)}: Cycles at equal time is within the reference's own "
                      f"noise: use a reference of more samples (--ref-spp)")
            elif c is not None:
                ratio = r2["errors"]["Combined"][3] / max(c["errors"]["Combined"][3], 1e-30)
                r2["rmse_ratio_to_cycles_equal_time"] = ratio
                vratio = r2["errors"]["Volume"][3] / max(c["errors"]["Volume"][3], 1e-30)
                print(f"  {_label(r2)}: RMSE {ratio:.2f}x Cycles' at equal time "
                      f"({r2['seconds']:.0f} s; volume light {vratio:.2f}x)")
        dump()
        if not args.no_figures:
            figures(name, scene_rows, records)
    if args.readme and rows:
        write_readme(markdown(rows, "bench/bench_cache.py " + " ".join(argv if argv is not None
                                                                        else sys.argv[1:])))
    return 0


def seed_argv(argv, seed, json_path, ref_seed=None):
    """The argv of one seed's run of --seeds: without --seeds, --seed and
    --json (and their values), with this seed, its JSON and, unless argv
    names one, the one reference (--ref-seed 1001) every seed is measured
    against."""
    rest, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        if a.split("=")[0] in ("--seeds", "--seed", "--json"):
            skip = "=" not in a
            continue
        rest.append(a)
    if ref_seed is None:
        rest += ["--ref-seed", "1001"]
    return rest + ["--seed", str(seed), "--json", json_path]


def _over_seeds(args, argv):
    """--seeds: main() once per seed, then bench_seeds.py's summary (equal
    error seed by seed and the means over the seeds)."""
    stem = str(pathlib.Path(args.json).with_suffix(""))
    paths = []
    for seed in (int(v) for v in args.seeds.split(",") if v):
        paths.append(f"{stem}_seed{seed}.json")
        print(f"\n=== seed {seed} ===", flush=True)
        main(seed_argv(argv, seed, paths[-1], args.ref_seed))
    spec = importlib.util.spec_from_file_location("bench_seeds", HERE / "bench_seeds.py")
    seeds_mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(seeds_mod)
    print(f"\n=== over seeds {args.seeds} ===", flush=True)
    return seeds_mod.main(paths, bench=sys.modules[__name__])


if __name__ == "__main__":
    sys.exit(main())
