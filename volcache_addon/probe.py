"""`python -m volcache probe SCENE --at X Y Z`: L, ∇L and HL of the single- and
multiple-scattering caches at one medium point (the record estimator of
issue 3, core/estimator.py), for inspecting what a cache record would hold.

    python -m volcache probe statues.blend --at 0.5 -1 1.2 --json
    python -m volcache probe statues.blend --at 0.5 -1 1.2 --gradients occlusion-unaware

Wiring (volcache_addon/cli.py): `add_probe_parser(sub)` in build_parser and
`"probe": probe_main` in main's command table. User mistakes raise
SceneError (main prints them and exits with 2); `probe_main` returns 0.

JSON output: {"point", "gradients", "directions", "seed", "single": {...},
"multiple": {...}, "stats"}, each cache with "L" (3, RGB), "grad" (3x3,
channel by axis) and "hess" (3x3x3, channel by axis by axis; null with
--gradients occlusion-unaware: the Jarosz 2008 baseline is first order).
"""

from __future__ import annotations

import json
import sys

import numpy as np

from ..core.errors import SceneError

GRADIENTS = ("occlusion-aware", "occlusion-unaware")


def _number(kind, lo, what):
    import argparse

    def parse(text):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"'{text}' is not {what}") from None
        if not np.isfinite(v) or v < lo:
            raise argparse.ArgumentTypeError(f"'{text}' is out of range ({what})")
        return v
    return parse


def _coord(text):
    import argparse
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
    if not np.isfinite(v):
        raise argparse.ArgumentTypeError(f"'{text}' is not a finite number")
    return v


def add_probe_parser(subparsers):
    """Add the `probe` command to the CLI's subparsers; returns its parser."""
    p = subparsers.add_parser(
        "probe", help="print L, its gradient and Hessian of both caches at a point",
        description="Estimate the in-scattered radiance L (RGB) at one point in the medium, "
                    "with its gradient and Hessian, for the single-scattering cache (light "
                    "straight from the emitters) and the multiple-scattering cache (light "
                    "that scattered or reflected before), as a cache record would hold them.",
        epilog="exit codes: 0 success, 2 bad input, 1 internal error")
    p.add_argument("scene", metavar="SCENE", help="a .blend file or a VolCache scene (.npz)")
    p.add_argument("--at", nargs=3, type=_coord, required=True, metavar=("X", "Y", "Z"),
                   help="the point, in world coordinates (Blender units)")
    p.add_argument("--gradients", choices=GRADIENTS, default=GRADIENTS[0],
                   help="occlusion-aware (default: the triangulated proxy, with Hessians) or "
                        "occlusion-unaware (Jarosz et al. 2008, first order: no Hessian)")
    p.add_argument("--directions", type=_number(int, 8, "an integer >= 8"), default=4096,
                   metavar="N", help="sphere-grid directions (default: 4096)")
    p.add_argument("--steps", type=_number(int, 2, "an integer >= 2"), default=16,
                   metavar="N", help="ray-march steps per direction (default: 16)")
    p.add_argument("--seed", type=_number(int, 0, "an integer >= 0"), default=0, metavar="N",
                   help="random seed (default: 0)")
    p.add_argument("--threads", type=_number(int, 0, "an integer >= 0"), default=0,
                   metavar="N", help="worker threads (default: 0 = all cores)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    from .cli import add_blend_choice   # here: cli imports this module
    add_blend_choice(p)
    return p


def probe(scene, point, gradients=GRADIENTS[0], directions=4096, steps=16, seed=0, threads=0):
    """The probe's result as JSON-friendly data (see the module doc)."""
    from ..core.estimator import EstimatorSettings, RecordEstimator
    if gradients not in GRADIENTS:
        raise SceneError(f"gradients '{gradients}' is not supported "
                         f"(choose one of: {', '.join(GRADIENTS)})")
    if scene.medium is None:
        raise SceneError("the scene has no medium (a World volume or a mesh with a volume "
                         "material): there is no in-scattered radiance to probe")
    x = np.asarray(point, np.float64).reshape(1, 3)
    est = RecordEstimator(scene, EstimatorSettings(directions=directions, steps=steps,
                                                   threads=threads))
    try:
        if not est.geom.inside(x)[0]:
            raise SceneError(f"the point ({x[0, 0]:g}, {x[0, 1]:g}, {x[0, 2]:g}) is not inside "
                             "the medium (probe a point inside the volume's container)")
        r = est.estimate(x, seed=seed)
    finally:
        est.caster.close()
    out = {"point": x[0].tolist(), "gradients": gradients, "directions": est.grid.n_dirs,
           "steps": steps, "seed": seed}
    for name in ("single", "multiple"):
        c = getattr(r, name)
        aware = gradients == GRADIENTS[0]
        out[name] = {"L": c.L[0].tolist(),
                     "grad": (c.grad if aware else c.baseline_grad)[0].tolist(),
                     "hess": c.hess[0].tolist() if aware else None}
    out["stats"] = {k: v for k, v in r.stats.items()
                    if k in ("rays", "time", "triangles", "clamped", "medium_mode")}
    return out


def _format(res):
    lines = [f"point ({', '.join(f'{v:g}' for v in res['point'])}), {res['directions']} "
             f"directions, {res['steps']} steps, seed {res['seed']}, {res['gradients']} "
             "gradients"]
    for name in ("single", "multiple"):
        c = res[name]
        lines.append(f"{name}:")
        lines.append("  L      " + "  ".join(f"{v:12.5g}" for v in c["L"]) + "   (R G B)")
        for ch, row in zip("RGB", c["grad"]):
            lines.append(f"  grad {ch} " + "  ".join(f"{v:12.5g}" for v in row) + "   (x y z)")
        if c["hess"] is not None:
            for ch, H in zip("RGB", c["hess"]):
                for i, row in enumerate(H):
                    lab = f"  hess {ch} " if i == 0 else "         "
                    lines.append(lab + "  ".join(f"{v:12.5g}" for v in row))
        else:
            lines.append("  hess   (none: the occlusion-unaware baseline is first order)")
    s = res["stats"]
    lines.append(f"{s['rays']} rays in {s['time']:.2f} s")
    return "\n".join(lines)


def probe_main(args) -> int:
    """The `probe` command (args from `add_probe_parser`)."""
    from .cli import load_scene
    scene = load_scene(args.scene, args.scene_name, args.view_layer)
    res = probe(scene, args.at, gradients=args.gradients, directions=args.directions,
                steps=args.steps, seed=args.seed, threads=args.threads)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(_format(res))
    sys.stdout.flush()
    return 0
