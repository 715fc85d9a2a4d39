"""The command line: `python -m volcache render|info ...` (see `--help`).

`main(argv=None) -> int` returns the exit code: 0 success, 2 bad input (a
message without traceback, nothing written), 1 internal error (with the
traceback), 130 cancelled by Ctrl-C (nothing written).

bpy is imported only to read a .blend (through `blend_io.load_blend`), so
`.npz` scenes render in plain Python.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import sys
import threading
import time
import traceback
from collections import Counter

import numpy as np

from ..core import render as core_render
from ..core.errors import Cancelled, SceneError
from .probe import add_probe_parser, probe_main

EXIT_OK, EXIT_INTERNAL, EXIT_BAD_INPUT, EXIT_CANCELLED = 0, 1, 2, 130
PROGRESS_LINE_EVERY = 5.0  # seconds between plain progress lines when stderr is no TTY

_BLEND_MAGIC = (b"BLENDER", b"\x28\xb5\x2f\xfd", b"\x1f\x8b")  # plain, zstd, gzip


class _BadInput(Exception):
    """A user mistake found by the CLI itself (like SceneError, exit code 2)."""


# --------------------------------------------------------------------------- arguments

def _number(kind, lo=None, hi=None, lo_open=False, what="a number"):
    def parse(text):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"'{text}' is not {what}") from None
        if not np.isfinite(v) or (lo is not None and (v <= lo if lo_open else v < lo)) \
                or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"'{text}' is out of range ({what})")
        return v
    return parse


def _length_or_auto(text):
    """--near-light: 'auto' (None: per lamp, core/light_shell.py) or a length >= 0."""
    if text.strip().lower() == "auto":
        return None
    return _number(float, 0, what="a length >= 0 or 'auto'")(text)


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        # argparse's own exit code for bad usage is already 2; keep its format
        # but never let SystemExit escape main()
        self.print_usage(sys.stderr)
        raise _BadInput(f"{self.prog}: error: {message}")


def add_blend_choice(p, exr=False):
    """--scene and --view-layer: which of a .blend's scenes and view layers to
    export (the file's active ones by default)."""
    p.add_argument("--scene", dest="scene_name", metavar="NAME", default=None,
                   help="the .blend's scene to use (default: its active scene)")
    p.add_argument("--view-layer", dest="view_layer", metavar="NAME", default=None,
                   help="that scene's view layer to use (default: its active view layer)"
                        + ("; the EXR's layers are then named NAME.Combined, ..." if exr else ""))


def _preset_text(name):
    return " ".join(f"--{k.replace('_', '-')} {v}" for k, v in core_render.PRESETS[name].items())


def _apply_preset(args, argv):
    """Fill the preset's settings into `args` where the command line did not
    give them: an explicit option always wins over the preset."""
    if getattr(args, "preset", None) is None:
        return args
    p = build_parser()
    render = p._subparsers._group_actions[0].choices["render"]
    for a in render._actions:
        a.default = argparse.SUPPRESS
    given = vars(p.parse_args(argv))
    for field, value in core_render.PRESETS[args.preset].items():
        if field not in given:
            setattr(args, field, value)
    return args


def build_parser():
    d = core_render.RenderSettings()
    p = _Parser(prog="python -m volcache",
                description="VolCache: render participating media (fog, haze, light "
                            "shafts) from a Blender scene or a saved VolCache scene.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    r = sub.add_parser(
        "render", help="render a scene to a multilayer EXR (and a PNG preview)",
        description="Render SCENE to a float32 multilayer OpenEXR (layers ViewLayer.Combined "
                    "plus the passes Surface, VolumeSingle, VolumeMultiple) and, unless "
                    "--no-png, an sRGB 8-bit PNG preview beside it. Ctrl-C cancels: "
                    "nothing is written and the exit code is 130.",
        epilog="exit codes: 0 success, 2 bad input (nothing written), 1 internal error, "
               "130 cancelled")
    r.add_argument("scene", metavar="SCENE", help="a .blend file or a VolCache scene (.npz)")
    r.add_argument("-o", "--output", metavar="OUT.exr", required=True,
                   help="the EXR file to write (must end in .exr)")
    add_blend_choice(r, exr=True)
    r.add_argument("--preset", choices=sorted(core_render.PRESETS), default=None,
                   help="start from named settings; options given as well override them. "
                        "fast: " + _preset_text("fast"))
    r.add_argument("--method", choices=core_render.METHODS, default=d.method,
                   help=f"rendering method (default: {d.method}; pt = volumetric path tracer)")
    r.add_argument("--spp", type=_number(int, 1, what="an integer >= 1"), default=d.spp,
                   metavar="N", help=f"samples per pixel (default: {d.spp}); "
                                     "ignored with --time-budget")
    r.add_argument("--time-budget", type=_number(float, 0, lo_open=True, what="seconds > 0"),
                   default=None, metavar="S",
                   help="render passes of samples until S seconds are spent, "
                        "instead of a fixed --spp")
    r.add_argument("--resolution-scale", type=_number(float, 0, 400, lo_open=True,
                                                      what="a percentage in (0, 400]"),
                   default=100.0, metavar="PCT",
                   help="percentage of the scene's resolution (default: 100)")
    r.add_argument("--seed", type=_number(int, 0, what="an integer >= 0"), default=d.seed,
                   metavar="N", help=f"random seed (default: {d.seed})")
    r.add_argument("--threads", type=_number(int, 0, what="an integer >= 0"), default=d.threads,
                   metavar="N", help="worker threads (default: 0 = all cores)")
    r.add_argument("--stats-json", metavar="PATH",
                   help="also write timings, sample counts, scene counts and warnings as JSON "
                        "(cache methods: record counts, placing vs rendering time, cache queries)")
    c = r.add_argument_group(
        "cache methods", "options of cache1, cache2-iso and cache2-aniso (ignored by pt)")
    c.add_argument("--eps-single", type=_number(float, 0, lo_open=True, what="a number > 0"),
                   default=d.eps_single, metavar="X",
                   help=f"error threshold of the single-scattering cache (default: "
                        f"{d.eps_single:g}; cache1: Jarosz 2008 tolerance; cache2-*: integrated "
                        "error in units of (scene diagonal / 10)^3)")
    c.add_argument("--eps-multiple", type=_number(float, 0, lo_open=True, what="a number > 0"),
                   default=d.eps_multiple, metavar="Y",
                   help=f"error threshold of the multiple-scattering cache (default: "
                        f"{d.eps_multiple:g})")
    c.add_argument("--directions", type=_number(int, 8, what="an integer >= 8"),
                   default=d.directions, metavar="N",
                   help=f"directions traced per cache record (default: {d.directions})")
    c.add_argument("--single-scattering", choices=core_render.SINGLE_SCATTERING,
                   default=d.single_scattering,
                   help="auto (default): sun, point and spot lights sampled along each "
                        "camera ray, every other light in the single-scattering cache (the "
                        "paper's cache is for finite lights; on patio.blend's sun 0.55-0.65x "
                        "Cycles' error at equal time against 1.19x, docs/cache.md §15); cache: "
                        "the paper's, sun lights cached too; direct: every light sampled along "
                        "each camera ray, only multiple scattering cached (docs/cache.md §8)")
    c.add_argument("--direct-samples", type=_number(int, 1, what="an integer >= 1"),
                   default=d.direct_samples, metavar="N",
                   help=f"light samples per camera ray and light sampled along it (sun "
                        f"lights with auto, every light with direct; default: "
                        f"{d.direct_samples})")
    c.add_argument("--near-light", type=_length_or_auto, default=d.near_light, metavar="M|auto",
                   help="with the single-scattering cache: march points closer than M to a "
                        "lamp's surface sample the lamps instead of looking the cache up, and "
                        "get no records. Default 'auto': per lamp, as far out as the cache's "
                        "own regions would be cut short at the lamp by --light-clip, where "
                        "they would tile its surroundings with small records (smaller at a "
                        "smaller --eps-single; docs/cache.md §14); 0: off, the paper's cache "
                        "everywhere")
    c.add_argument("--light-clip", type=_number(float, 0, 1, lo_open=True,
                                                what="a fraction in (0, 1]"),
                   default=d.light_clip, metavar="F",
                   help="with the single-scattering cache: no record's region reaches farther "
                        "than F times its distance to a lamp's surface (default: "
                        f"{d.light_clip:g}, up to the lamp; a lamp's fall-off is convex and "
                        "first-order records under-estimate it across a region that large; "
                        "0.5 with --near-light 0.24 and --error-floor 0.34 gave statues.blend "
                        "0.37x Cycles' error at equal time; around small lamps it places many "
                        "more records, docs/cache.md §12)")
    c.add_argument("--multiple-gradient", type=_number(float, 0, 1, what="a factor in [0, 1]"),
                   default=d.multiple_gradient, metavar="F",
                   help=f"the multiple-scattering cache's gradients are scaled by F before "
                        f"they extrapolate (default: {d.multiple_gradient:g}; 1: the paper's). "
                        "One estimate of them is too noisy, and too steep next to the fog's "
                        "walls, for the regions it spans: 0.5 gave 31-36%% lower multiple-"
                        "scattering error on statues, patio and fog_box (docs/cache.md §7 "
                        "item 9)")
    c.add_argument("--outline-fill", action="store_true",
                   help="cache2 methods: give the single cache's derivatives back the share of "
                        "each lamp or emissive mesh that the proxy drops at its outline (off: "
                        "the paper's proxy alone, which sees about half the gradient a metre "
                        "from a lamp a few grid cells wide; on, statues.blend's fog came "
                        "within 1%% of Cycles' brightness instead of 5%%; with --near-light 0.24 it "
                        "reached statues' and fog_box's error with the fewest records measured, "
                        "but left the fog around small lamps 1-2.5%% dark; docs/cache.md §13)")
    c.add_argument("--error-floor", type=_number(float, 0, what="a number >= 0"),
                   default=d.error_floor, metavar="F",
                   help="the error metric's luminance floor, a fraction of the mean luminance "
                        f"of each cache's records (default: {d.error_floor:g}); records darker "
                        "than the floor are sized as if that bright, so dim fog does not fill "
                        "with small records")
    c.add_argument("--no-cache-bounces", dest="cache_bounces", action="store_false",
                   help="path-trace the fog that surfaces' bounce rays cross instead of taking "
                        "its multiple scattering from the cache where the cache covers it "
                        "(noisier; docs/cache.md §9)")
    c.add_argument("--surface-paths", type=_number(int, 1, what="an integer >= 1"), default=1,
                   metavar="K",
                   help="cache methods: surface paths per camera sample, each from a camera "
                        "ray of its own through the pixel, averaged (default: 1, the fog's own "
                        "ray; 2-4 give the surfaces, their edges and shadows more samples than "
                        "the fog's march, docs/cache.md §10-11)")
    c.add_argument("--march-stride", type=_number(int, 1, what="an integer >= 1"), default=None,
                   metavar="K",
                   help="each camera sample looks the caches up at every K-th march step only "
                        "(weight K; a pixel's samples take the steps in turn): fewer lookups "
                        "per sample, so more samples per pixel in the same time (default: 1; "
                        "docs/cache.md §4)")
    c.add_argument("--march-step", type=_number(float, 0, what="a length >= 0"), default=None,
                   metavar="M", help="camera-ray march step in scene units (default: from the "
                                     "scene size and the medium's density)")
    c.add_argument("--radius-min", type=_number(float, 0, what="a length >= 0"), default=None,
                   metavar="M", help="smallest record radius (default: about one pixel's "
                                     "footprint, at least scene diagonal / 2000)")
    c.add_argument("--radius-max", type=_number(float, 0, what="a length >= 0"), default=None,
                   metavar="M", help="largest record radius (default: scene diagonal / 10)")
    c.add_argument("--records", metavar="OUT.npz",
                   help="write the cache records (single and multiple) to this file")
    c.add_argument("--load-records", metavar="IN.npz",
                   help="start from the records in this file (written by --records); new "
                        "records are placed only where they do not cover")
    g = r.add_mutually_exclusive_group()
    g.add_argument("--png", metavar="PATH",
                   help="where to write the PNG preview (default: OUT with .png)")
    g.add_argument("--no-png", action="store_true", help="write no PNG preview")
    r.add_argument("-q", "--quiet", action="store_true",
                   help="print no progress and no summary (warnings and errors still go to stderr)")

    i = sub.add_parser("info", help="describe what a scene contains",
                       description="Print what SCENE exports to: triangle counts, lights by "
                                   "kind, the medium, bounce limits, resolution, warnings.")
    i.add_argument("scene", metavar="SCENE", help="a .blend file or a VolCache scene (.npz)")
    i.add_argument("--json", action="store_true", help="print the same as JSON")
    add_blend_choice(i)
    add_probe_parser(sub)
    return p


# --------------------------------------------------------------------------- scenes

def load_scene(path, scene=None, view_layer=None):
    """A core Scene from a .blend (through blend_io, which imports bpy) or an
    .npz; `scene` and `view_layer` name a .blend's scene and view layer."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise _BadInput(f"scene file '{path}' does not exist")
    if os.path.isdir(path):
        raise _BadInput(f"scene '{path}' is a folder, not a .blend or .npz file")
    with open(path, "rb") as f:
        head = f.read(8)
    ext = os.path.splitext(path)[1].lower()
    is_blend = head.startswith(_BLEND_MAGIC)
    if ext == ".blend" and not is_blend:
        raise _BadInput(f"'{path}' is not a .blend file (it does not start like one)")
    if is_blend and ext != ".npz":
        # Blender prints "Read blend: ..." on stdout; keep stdout for our
        # output (info --json must stay parseable)
        with _stdout_to_stderr():
            from . import blend_io  # imports bpy
            return blend_io.load_blend(path, scene=scene, view_layer=view_layer)
    if ext == ".npz" or head.startswith(b"PK"):
        if scene is not None or view_layer is not None:
            raise _BadInput(f"--scene and --view-layer choose among a .blend's scenes; "
                            f"'{path}' is a VolCache scene (.npz), which holds one")
        from ..core.scene import Scene
        try:
            return Scene.load(path)
        except (TypeError, KeyError, AttributeError) as e:  # a zip that is not a scene
            raise _BadInput(f"'{path}' is not a valid VolCache scene file ({e})") from None
    raise _BadInput(f"'{path}' is neither a .blend file nor a VolCache scene (.npz)")


class _stdout_to_stderr:
    """Point file descriptor 1 at stderr for a while (C code prints there too)."""

    def __enter__(self):
        sys.stdout.flush()
        try:
            self.saved = os.dup(1)
            os.dup2(2, 1)
        except OSError:  # no real descriptors (embedded): leave things as they are
            self.saved = None
        return self

    def __exit__(self, *exc):
        if self.saved is not None:
            sys.stdout.flush()
            os.dup2(self.saved, 1)
            os.close(self.saved)


def _rgb(v):
    return [round(float(x), 6) for x in np.asarray(v).reshape(-1)]


def scene_info(scene):
    """What a scene holds, as JSON-friendly data (for `info` and --stats-json)."""
    n_emissive = int(len(scene.emissive_triangles))
    info = {
        "name": scene.name,
        "resolution": [scene.width, scene.height],
        "triangles": {
            "surfaces": int(len(scene.surface_vertices)),
            "emissive": n_emissive,
            "container_boundaries": int(len(scene.boundary_vertices)),
        },
        "materials": int(len(scene.material_albedo)),
        "lights": dict(sorted(Counter(l.kind for l in scene.lights).items())),
        "background": _rgb(scene.background),
        "bounces": dataclasses.asdict(scene.bounces),
        "warnings": list(scene.warnings),
    }
    m = scene.medium
    if m is None:
        info["medium"] = None
    else:
        st = m.sigma_t
        albedo = np.divide(m.sigma_s, st, out=np.zeros(3), where=st > 0)
        info["medium"] = {
            "name": m.name,
            "sigma_s": _rgb(m.sigma_s), "sigma_a": _rgb(m.sigma_a),
            "sigma_t": _rgb(st), "albedo": _rgb(albedo),
            "where": ("fills the world" if m.fills_world else
                      f"inside the containers ({len(scene.boundary_vertices)} boundary triangles)"),
        }
    return info


def _format_info(info, path):
    t = info["triangles"]
    lines = [f"scene '{info['name'] or os.path.basename(path)}' ({path})",
             f"  resolution     {info['resolution'][0]} x {info['resolution'][1]}",
             f"  triangles      {t['surfaces']} surface ({t['emissive']} emissive), "
             f"{t['container_boundaries']} container boundary",
             f"  materials      {info['materials']}"]
    lights = ", ".join(f"{n} {k}" for k, n in info["lights"].items()) or "none"
    lines.append(f"  lights         {lights}")
    m = info["medium"]
    if m is None:
        lines.append("  medium         none")
    else:
        lines += [f"  medium         '{m['name'] or '(unnamed)'}', {m['where']}",
                  f"    sigma_s      {m['sigma_s']} /m",
                  f"    sigma_a      {m['sigma_a']} /m",
                  f"    sigma_t      {m['sigma_t']} /m",
                  f"    albedo       {m['albedo']}"]
    b = info["bounces"]
    lines.append("  bounces        " + ", ".join(f"{k} {v}" for k, v in b.items()))
    lines.append(f"  background     {info['background']}")
    lines.append(f"  warnings       {len(info['warnings'])}")
    lines += [f"    - {w}" for w in info["warnings"]]
    return "\n".join(lines)


# --------------------------------------------------------------------------- progress

class _Progress:
    """A bar on a TTY, else a plain line every few seconds; silent when quiet."""

    def __init__(self, stream, quiet):
        self.stream, self.quiet = stream, quiet
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self.last = 0.0 if self.tty else self.t0
        self.drawn = False

    def __call__(self, fraction, phase="rendering"):
        if self.quiet:
            return
        now = time.perf_counter()
        if now - self.last < (0.1 if self.tty else PROGRESS_LINE_EVERY):
            return
        self.last = now
        f = min(max(float(fraction), 0.0), 1.0)
        el = now - self.t0
        eta = f" ~{_hms(el * (1 - f) / f)} left" if f > 0.01 else ""
        if self.tty:
            n = int(30 * f)
            self.stream.write(f"\r[{'#' * n}{'.' * (30 - n)}] {100 * f:5.1f}% {phase:<16} "
                              f"{_hms(el)}{eta}\x1b[K")
            self.drawn = True
        else:
            self.stream.write(f"{phase}: {100 * f:.0f}% after {_hms(el)}{eta}\n")
        self.stream.flush()

    def done(self):
        if self.drawn:
            self.stream.write("\n")
            self.stream.flush()
            self.drawn = False


def _hms(s):
    s = int(round(s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


class _CtrlC:
    """First Ctrl-C asks the core to cancel (it stops within a second or two);
    a second one interrupts at once. Off the main thread signals cannot be
    caught, so KeyboardInterrupt alone is relied on there."""

    def __init__(self):
        self.event = threading.Event()
        self.old = None

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self.old = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.event.is_set():
            raise KeyboardInterrupt
        self.event.set()
        sys.stderr.write("\ncancelling... (Ctrl-C again to stop at once)\n")
        sys.stderr.flush()

    def __exit__(self, *exc):
        if self.old is not None:
            signal.signal(signal.SIGINT, self.old)

    def __call__(self):
        return self.event.is_set()


# --------------------------------------------------------------------------- commands

def _check_writable(path, what):
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise _BadInput(f"cannot write the {what} '{path}': the folder '{folder}' does not exist")
    if os.path.isdir(path):
        raise _BadInput(f"cannot write the {what} '{path}': it is a folder")
    if not os.access(folder, os.W_OK):
        raise _BadInput(f"cannot write the {what} '{path}': the folder '{folder}' is not writable")


def _jsonable(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if dataclasses.is_dataclass(o):
        return dataclasses.asdict(o)
    return str(o)


def _warn(msgs):
    for w in msgs:
        print(f"warning: {w}", file=sys.stderr)


def _write_json(path, data, staged=None):
    from ..core.exr import atomic_write
    text = json.dumps(data, indent=2, default=_jsonable) + "\n"

    def write(tmp):
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
    atomic_write(path, write, ".json", staged)


def cmd_render(args):
    from ..core import exr, png

    out = args.output
    if not out.lower().endswith(".exr"):
        raise _BadInput(f"the output '{out}' must end in .exr")
    png_path = None if args.no_png else (args.png or os.path.splitext(out)[0] + ".png")
    cache_method = args.method in core_render.CACHE_METHODS
    if (args.records or args.load_records) and not cache_method:
        raise _BadInput(f"--records and --load-records need a cache method "
                        f"({', '.join(core_render.CACHE_METHODS)}), not '{args.method}'")
    if args.load_records and not os.path.isfile(args.load_records):
        raise _BadInput(f"the cache file '{args.load_records}' given to --load-records "
                        "does not exist")
    targets = [(out, "EXR")] + ([(png_path, "PNG preview")] if png_path else []) \
        + ([(args.stats_json, "stats JSON")] if args.stats_json else []) \
        + ([(args.records, "cache file")] if args.records else [])
    paths = [os.path.abspath(p) for p, _ in targets]
    if len(set(paths)) != len(paths):
        raise _BadInput("the EXR, PNG, stats JSON and cache file paths must differ")
    cache_kw = {}
    if cache_method:
        cache_kw = dict(eps_single=args.eps_single, eps_multiple=args.eps_multiple,
                        directions=args.directions, march_step=args.march_step,
                        march_stride=args.march_stride, surface_paths=args.surface_paths,
                        single_scattering=args.single_scattering,
                        direct_samples=args.direct_samples, cache_bounces=args.cache_bounces,
                        near_light=args.near_light, light_clip=args.light_clip,
                        outline_fill=args.outline_fill,
                        multiple_gradient=args.multiple_gradient,
                        error_floor=args.error_floor,
                        radius_min=args.radius_min, radius_max=args.radius_max,
                        load_records=args.load_records)
    settings = core_render.RenderSettings(
        method=args.method, spp=args.spp, time_budget=args.time_budget,
        resolution_scale=args.resolution_scale / 100.0, seed=args.seed, threads=args.threads,
        **cache_kw)
    settings.validate()
    # refuse unwritable outputs before a long render, not after it
    for p, what in targets:
        _check_writable(p, what)

    t0 = time.perf_counter()
    scene = load_scene(args.scene, args.scene_name, args.view_layer)
    t_load = time.perf_counter() - t0
    _warn(scene.warnings)

    progress = _Progress(sys.stderr, args.quiet)
    with _CtrlC() as cancel:
        # announced once Ctrl-C is handled (the CLI test waits for this line)
        if not args.quiet:
            res = f"{scene.width}x{scene.height}" + (
                f" at {args.resolution_scale:g}%" if args.resolution_scale != 100 else "")
            budget = (f"{settings.time_budget:g} s budget" if settings.time_budget is not None
                      else f"{settings.spp} spp")
            print(f"rendering '{scene.name or os.path.basename(args.scene)}' {res} "
                  f"with {settings.method}, {budget} (Ctrl-C cancels)", file=sys.stderr, flush=True)
        t1 = time.perf_counter()
        try:
            result = core_render.render(scene, settings, progress=progress, cancel=cancel)
        finally:
            progress.done()
        t_render = time.perf_counter() - t1
        if cancel():
            raise Cancelled()
        # the core may repeat the scene's warnings in its result; print each once
        warnings = list(scene.warnings) + [w for w in result.warnings if w not in scene.warnings]
        _warn(warnings[len(scene.warnings):])

        # every output is staged and moved into place together at the end, so a
        # failed or interrupted write leaves the files as they were
        staged = exr.Staged()
        t2 = time.perf_counter()
        try:
            meta = {"Software": "VolCache", "volcache.method": settings.method,
                    "volcache.seed": settings.seed, "volcache.scene": scene.name or
                    os.path.basename(args.scene)}
            spp = result.stats.get("spp")
            if spp is not None:
                meta["volcache.spp"] = spp
            exr.write_exr(out, result.layers, view_layer=args.view_layer or "ViewLayer",
                          metadata=meta, staged=staged)
            if png_path:
                png.write_png_preview(png_path, result.combined, staged=staged)
            if args.records:
                from ..core.records import save_cache
                cache_meta = dict(result.cache_meta or {},
                                  scene=scene.name or os.path.basename(args.scene))
                exr.atomic_write(args.records, lambda tmp: save_cache(
                    tmp, result.records or {}, meta=cache_meta), ".npz", staged)
            t_write = time.perf_counter() - t2
            if args.stats_json:
                _write_json(args.stats_json, {
                    "scene": os.path.abspath(args.scene),
                    "outputs": {"exr": os.path.abspath(out),
                                "png": os.path.abspath(png_path) if png_path else None},
                    "settings": dataclasses.asdict(settings),
                    "resolution": [int(result.combined.shape[1]), int(result.combined.shape[0])],
                    "layers": list(result.layers),
                    "time_s": {"load": t_load, "render": t_render, "write": t_write,
                               "total": time.perf_counter() - t0},
                    "stats": result.stats,
                    "scene_counts": scene_info(scene),
                    "warnings": warnings,
                }, staged)
            if cancel():  # Ctrl-C while writing: honour it, leave nothing behind
                raise Cancelled()
            staged.commit()
        except BaseException:
            staged.discard()
            raise

    if not args.quiet:
        h, w = result.combined.shape[:2]
        spp = result.stats.get("spp", settings.spp if settings.time_budget is None else "?")
        print(f"rendered {w}x{h} with {settings.method} at {spp} spp in {t_render:.2f} s "
              f"(load {t_load:.2f} s)")
        print(f"  EXR   {out} ({', '.join(result.layers)})")
        if png_path:
            print(f"  PNG   {png_path}")
        if args.stats_json:
            print(f"  stats {args.stats_json}")
        rc = result.stats.get("records")
        if rc is not None:
            print(f"  records single {rc['single']}, multiple {rc['multiple']} "
                  f"(placing {result.stats['time_placing']:.2f} s, rendering "
                  f"{result.stats['time_rendering']:.2f} s)"
                  + (f", written to {args.records}" if args.records else ""))
            along = result.stats.get("lights_sampled_along_rays") or []
            if along and settings.single_scattering != "direct":
                print(f"  sampled along the camera rays, not cached: "
                      f"{', '.join(map(str, along))} (--single-scattering)")
            shell = result.stats.get("near_light", 0.0)
            if shell > 0 and result.stats.get("single_cache"):
                print(f"  lamps sampled, not cached, within {shell:.3g} m of their surfaces "
                      f"({result.stats['near_light_points']} march points; --near-light)")
    return EXIT_OK


def cmd_info(args):
    scene = load_scene(args.scene, args.scene_name, args.view_layer)
    info = scene_info(scene)
    if args.json:
        print(json.dumps(dict(info, path=os.path.abspath(args.scene)), indent=2,
                         default=_jsonable))
    else:
        print(_format_info(info, args.scene))
    return EXIT_OK


def main(argv=None):
    try:
        args = _apply_preset(build_parser().parse_args(argv), argv)
    except _BadInput as e:
        print(e, file=sys.stderr)
        return EXIT_BAD_INPUT
    except SystemExit as e:  # --help
        return e.code if isinstance(e.code, int) else EXIT_OK
    try:
        return {"render": cmd_render, "info": cmd_info, "probe": probe_main}[args.command](args)
    except (SceneError, _BadInput) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except BrokenPipeError:  # stdout closed early (`... | head`): not a failure of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_INTERNAL
    except (Cancelled, KeyboardInterrupt):
        print("cancelled; nothing was written", file=sys.stderr)
        return EXIT_CANCELLED
    except Exception:
        traceback.print_exc()
        print("internal error: VolCache failed unexpectedly (the traceback above is "
              "for a bug report)", file=sys.stderr)
        return EXIT_INTERNAL
