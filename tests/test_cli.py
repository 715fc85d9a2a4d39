"""`python -m volcache`: renders and describes a tiny scene; every bad input
gives exit code 2, its message, no traceback and no output file."""

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from volcache.core import exr, png
from volcache.core import render as core_render
from volcache.core.errors import Cancelled
from volcache.core.scene import AreaLight, Camera, Medium, PointLight, Scene
from volcache.volcache_addon import cli


W, H = 24, 16


def tiny_scene():
    """A floor, a glowing tile and a fog box lit by an area and a point light."""
    floor = np.array([[[-2, -2, 0], [2, -2, 0], [2, 2, 0]], [[-2, -2, 0], [2, 2, 0], [-2, 2, 0]]])
    tile = floor[:1] * 0.2 + np.array([0, 0, 0.5])
    # a closed box |x|,|y|,|z - 0.5| <= 0.5 with outward winding
    c = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (0, 1)], float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    box = np.array([t for a, b, cc, d in quads for t in ((c[a], c[b], c[cc]), (c[a], c[cc], c[d]))])
    return Scene(
        camera=Camera.look_at((0, -4, 1.5), (0, 0, 0.4), fov_deg=45, aspect=W / H),
        width=W, height=H,
        surface_vertices=np.concatenate([floor, tile]), surface_material=[0, 0, 1],
        material_albedo=[[0.7, 0.7, 0.7], [0.0, 0.0, 0.0]],
        material_emission=[[0, 0, 0], [2.0, 1.0, 0.5]], material_names=["floor", "glow"],
        boundary_vertices=box,
        medium=Medium([0.8, 0.6, 0.4], [0.2, 0.1, 0.0], name="fog"),
        lights=[AreaLight((0, 0, 2), (1, 0, 0), (0, 1, 0), (0, 0, -1), (4, 4, 4), name="key"),
                PointLight((1, -1, 1.5), (3, 3, 3), name="fill")],
        warnings=["material 'glass' is not supported and was exported as grey"],
        name="tiny")


@pytest.fixture
def scene_file(tmp_path):
    p = tmp_path / "tiny.npz"
    tiny_scene().save(p)
    return p


def run(*args, cwd=None):
    env = dict(os.environ, PYTHONFAULTHANDLER="1")
    return subprocess.run([sys.executable, "-m", "volcache", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd, env=env, timeout=300)


def files(folder):
    return sorted(p.name for p in pathlib.Path(folder).rglob("*"))


# --------------------------------------------------------------------------- info

def test_info_prints_counts_and_json(scene_file):
    r = run("info", scene_file)
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert "24 x 16" in out
    assert "3 surface (1 emissive), 12 container boundary" in out
    assert "1 area, 1 point" in out
    assert "'fog', inside the containers (12 boundary triangles)" in out
    assert "sigma_t      [1.0, 0.7, 0.4]" in out
    assert "albedo       [0.8, 0.857143, 1.0]" in out
    assert "material 'glass'" in out

    r = run("info", scene_file, "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["resolution"] == [W, H]
    assert d["triangles"] == {"surfaces": 3, "emissive": 1, "container_boundaries": 12}
    assert d["lights"] == {"area": 1, "point": 1}
    np.testing.assert_allclose(d["medium"]["sigma_t"], [1.0, 0.7, 0.4])
    np.testing.assert_allclose(d["medium"]["albedo"], [0.8, 0.6 / 0.7, 1.0], rtol=1e-5)
    assert d["bounces"]["volume"] == 4 and d["warnings"] == tiny_scene().warnings


def test_npz_scenes_never_import_bpy(scene_file):
    code = ("import sys; from volcache.volcache_addon import cli; "
            f"rc = cli.main(['info', {str(scene_file)!r}]); "
            "sys.exit(10 if 'bpy' in sys.modules else rc)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


# --------------------------------------------------------------------------- bad input

@pytest.fixture
def junk(tmp_path):
    (tmp_path / "junk.npz").write_bytes(b"this is not a zip file")
    (tmp_path / "junk.blend").write_bytes(b"nor a blend file")
    (tmp_path / "zip.npz").write_bytes(b"PK\x05\x06" + b"\0" * 18)  # an empty zip
    (tmp_path / "afile").write_text("x")
    return tmp_path


BAD = [
    (["render", "missing.npz", "-o", "out.exr"], "scene file 'missing.npz' does not exist"),
    (["info", "missing.blend"], "scene file 'missing.blend' does not exist"),
    (["render", "junk.npz", "-o", "out.exr"], "'junk.npz' is not a VolCache scene file"),
    (["info", "junk.blend"], "'junk.blend' is not a .blend file"),
    (["render", "zip.npz", "-o", "out.exr"], "'zip.npz' is not a"),
    (["render", "SCENE", "-o", "out.exr", "--spp", "0"], "argument --spp: '0' is out of range"),
    (["render", "SCENE", "-o", "out.exr", "--spp", "many"], "argument --spp: 'many' is not an integer"),
    (["render", "SCENE", "-o", "out.exr", "--method", "magic"], "argument --method: invalid choice: 'magic'"),
    (["render", "SCENE", "-o", "out.exr", "--time-budget", "-1"], "argument --time-budget"),
    (["render", "SCENE", "-o", "out.exr", "--resolution-scale", "0"], "argument --resolution-scale"),
    (["render", "SCENE", "-o", "out.exr", "--single-scattering", "both"],
     "argument --single-scattering: invalid choice: 'both'"),
    (["render", "SCENE", "-o", "out.exr", "--direct-samples", "0"],
     "argument --direct-samples: '0' is out of range (an integer >= 1)"),
    (["render", "SCENE", "-o", "out.exr", "--march-stride", "0"],
     "argument --march-stride: '0' is out of range (an integer >= 1)"),
    (["render", "SCENE", "-o", "out.exr", "--surface-paths", "0"],
     "argument --surface-paths: '0' is out of range (an integer >= 1)"),
    (["render", "SCENE", "-o", "out.exr", "--near-light", "-0.1"],
     "argument --near-light: '-0.1' is out of range (a length >= 0 or 'auto')"),
    (["render", "SCENE", "-o", "out.exr", "--near-light", "far"],
     "argument --near-light: 'far' is not a length >= 0 or 'auto'"),
    (["render", "SCENE", "-o", "out.exr", "--light-clip", "0"],
     "argument --light-clip: '0' is out of range (a fraction in (0, 1])"),
    (["render", "SCENE", "-o", "out.exr", "--light-clip", "1.5"],
     "argument --light-clip: '1.5' is out of range (a fraction in (0, 1])"),
    (["render", "SCENE", "-o", "out.exr", "--error-floor", "-1"],
     "argument --error-floor: '-1' is out of range (a number >= 0)"),
    (["render", "SCENE", "-o", "out.exr", "--multiple-gradient", "1.5"],
     "argument --multiple-gradient: '1.5' is out of range (a factor in [0, 1])"),
    (["render", "SCENE", "-o", "out.exr", "--single-scattering", "sun"],
     "argument --single-scattering: invalid choice: 'sun'"),
    (["render", "SCENE", "-o", "nowhere/out.exr"], "the folder '{tmp}/nowhere' does not exist"),
    (["render", "SCENE", "-o", "afile/out.exr"], "the folder '{tmp}/afile' does not exist"),
    (["render", "SCENE", "-o", "out.exr", "--stats-json", "nowhere/s.json"], "stats JSON"),
    (["render", "SCENE", "-o", "out.png"], "must end in .exr"),
    (["render", "SCENE", "-o", "out.exr", "--view-layer", "Top"],
     "is a VolCache scene (.npz), which holds one"),
    (["render", "SCENE"], "the following arguments are required: -o/--output"),
    (["render", "SCENE", "-o", "out.exr", "--png", "p.png", "--no-png"], "not allowed with"),
    ([], "the following arguments are required: COMMAND"),
]


@pytest.mark.parametrize("args, message", BAD, ids=[" ".join(a) or "nothing" for a, _ in BAD])
def test_bad_input_exit_2_with_message_and_nothing_written(junk, scene_file, args, message):
    args = [str(scene_file) if a == "SCENE" else a for a in args]
    before = files(junk)
    r = run(*args, cwd=junk)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert message.format(tmp=junk) in r.stderr
    assert "Traceback" not in r.stderr + r.stdout
    assert files(junk) == before


def test_help_describes_every_option():
    parser = cli.build_parser()
    r = run("render", "--help")
    assert r.returncode == 0
    sub = parser._subparsers._group_actions[0].choices["render"]
    for action in sub._actions:
        for opt in action.option_strings:
            assert opt in r.stdout
        assert action.help and action.help != "==SUPPRESS=="
    assert "{" + ",".join(core_render.METHODS) + "}" in r.stdout
    assert run("--help").returncode == 0 and "info" in run("--help").stdout


# --------------------------------------------------------------------------- render (in-process)

def fake_render(calls, spp_done=3):
    """Stands in for core.render.render: checks what the CLI passes and returns
    recognisable layers."""
    def render(scene, settings, progress=None, cancel=None):
        calls.append(settings)
        h, w = (max(1, round(n * settings.resolution_scale)) for n in (scene.height, scene.width))
        progress(0.5, "rendering")
        layers = {"Combined": np.ones((h, w, 4), np.float32)}
        layers["Combined"][..., 0] = np.linspace(0, 1, w)
        for i, name in enumerate(core_render.LAYERS):
            layers[name] = np.full((h, w, 3), i + 1, np.float32)
        # the real core repeats the scene's warnings in its result
        return core_render.RenderResult(layers, {"spp": spp_done, "paths": h * w * spp_done},
                                        scene.warnings + ["light 'x' was ignored"])
    return render


def test_render_in_process_writes_exr_png_stats(tmp_path, scene_file, monkeypatch, capsys):
    calls = []
    monkeypatch.setattr(core_render, "render", fake_render(calls))
    out = tmp_path / "o" / "img.exr"
    out.parent.mkdir()
    rc = cli.main(["render", str(scene_file), "-o", str(out), "--spp", "7", "--seed", "5",
                   "--resolution-scale", "50", "--threads", "1", "--stats-json",
                   str(tmp_path / "s.json")])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    s = calls[0]
    assert (s.method, s.spp, s.seed, s.threads, s.resolution_scale, s.time_budget) == \
        ("pt", 7, 5, 1, 0.5, None)
    assert files(out.parent) == ["img.exr", "img.png"]
    layers = exr.read_exr(out)
    assert layers["Combined"].shape == (H // 2, W // 2, 4)
    np.testing.assert_array_equal(layers["VolumeMultiple"], 3.0)
    np.testing.assert_array_equal(png.read_png(out.with_suffix(".png")),
                                  png.to_srgb8(layers["Combined"]))
    assert exr.read_exr_metadata(out)["volcache.spp"] == 3
    st = json.loads((tmp_path / "s.json").read_text())
    assert st["stats"] == {"spp": 3, "paths": 12 * 8 * 3}
    assert st["settings"]["spp"] == 7 and st["resolution"] == [12, 8]
    assert st["scene_counts"]["triangles"]["container_boundaries"] == 12
    assert st["warnings"] == tiny_scene().warnings + ["light 'x' was ignored"]
    # the cache options reach the core
    rc = cli.main(["render", str(scene_file), "-o", str(tmp_path / "c.exr"), "--method",
                   "cache2-aniso", "--single-scattering", "direct", "--direct-samples", "9",
                   "--quiet"])
    assert rc == 0
    assert (calls[-1].method, calls[-1].single_scattering, calls[-1].direct_samples) == \
        ("cache2-aniso", "direct", 9)
    assert calls[-1].cache_bounces
    assert calls[-1].march_stride is None
    rc = cli.main(["render", str(scene_file), "-o", str(tmp_path / "c.exr"), "--method",
                   "cache2-aniso", "--no-cache-bounces", "--march-stride", "4",
                   "--surface-paths", "2", "--quiet"])
    assert rc == 0 and not calls[-1].cache_bounces and calls[-1].march_stride == 4
    assert calls[-1].surface_paths == 2
    assert calls[-1].near_light is None              # auto, the core's default
    rc = cli.main(["render", str(scene_file), "-o", str(tmp_path / "c.exr"), "--method",
                   "cache1", "--near-light", "0.25", "--quiet"])
    assert rc == 0 and calls[-1].near_light == 0.25
    for text, want in (("0", 0.0), ("AUTO", None)):
        rc = cli.main(["render", str(scene_file), "-o", str(tmp_path / "c.exr"), "--method",
                       "cache1", "--near-light", text, "--quiet"])
        assert rc == 0 and calls[-1].near_light == want
    assert calls[-1].light_clip == 1.0 and calls[-1].error_floor == 0.05
    assert not calls[-1].outline_fill
    rc = cli.main(["render", str(scene_file), "-o", str(tmp_path / "c.exr"), "--method",
                   "cache2-aniso", "--light-clip", "0.5", "--error-floor", "0.34",
                   "--outline-fill", "--quiet"])
    assert rc == 0 and calls[-1].light_clip == 0.5 and calls[-1].error_floor == 0.34
    assert calls[-1].outline_fill
    assert set(st["time_s"]) == {"load", "render", "write", "total"}
    assert cap.err.count("material 'glass'") == 1 and "light 'x' was ignored" in cap.err
    assert "at 3 spp" in cap.out and str(out) in cap.out

    # --quiet prints nothing to stdout; --no-png and --png choose the preview
    assert cli.main(["render", str(scene_file), "-o", str(out), "--no-png", "-q"]) == 0
    assert capsys.readouterr().out == ""
    assert cli.main(["render", str(scene_file), "-o", str(tmp_path / "b.exr"), "-q",
                     "--png", str(tmp_path / "prev.png")]) == 0
    assert (tmp_path / "prev.png").exists() and not (tmp_path / "b.png").exists()


def test_preset_fills_what_the_command_line_leaves_out(tmp_path, scene_file, monkeypatch):
    """--preset fast gives the README's fastest settings; an option given as
    well wins, wherever it stands on the command line."""
    calls = []
    monkeypatch.setattr(core_render, "render", fake_render(calls))
    fast = core_render.PRESETS["fast"]
    fields = ("method", "single_scattering", "direct_samples", "surface_paths", "march_stride",
              "directions", "spp")
    assert set(fast) == set(fields)
    base = ["render", str(scene_file), "-o", str(tmp_path / "a.exr"), "--quiet", "--no-png"]
    assert cli.main(base + ["--preset", "fast"]) == 0
    assert {f: getattr(calls[-1], f) for f in fields} == fast
    assert (calls[-1].method, calls[-1].march_stride) == ("cache2-aniso", 4)
    assert cli.main(base[:2] + ["--spp", "3", "--march-stride=2"] + base[2:]
                    + ["--preset", "fast", "--eps-multiple", "0.1"]) == 0
    got = calls[-1]
    assert (got.spp, got.march_stride, got.eps_multiple) == (3, 2, 0.1)
    assert (got.single_scattering, got.surface_paths, got.directions) == ("direct", 4, 256)
    assert cli.main(base) == 0                      # no preset: the defaults
    assert (calls[-1].method, calls[-1].spp) == ("pt", core_render.RenderSettings().spp)
    r = run("render", scene_file, "-o", tmp_path / "b.exr", "--preset", "fastest")
    assert r.returncode == 2 and "argument --preset: invalid choice: 'fastest'" in r.stderr
    assert "fast: --method cache2-aniso" in " ".join(run("render", "--help").stdout.split())


def test_ctrl_c_cancels_and_writes_nothing(tmp_path, scene_file, monkeypatch, capsys):
    def render(scene, settings, progress=None, cancel=None):
        os.kill(os.getpid(), signal.SIGINT)  # the user presses Ctrl-C once
        for _ in range(1000):
            if cancel():
                raise Cancelled()
            time.sleep(0.01)
        raise AssertionError("the CLI never asked the core to cancel")
    monkeypatch.setattr(core_render, "render", render)
    # the handler the CLI must give back: Python's default, or SIG_IGN when
    # the test run was started in the background (nohup, `&`)
    before = signal.getsignal(signal.SIGINT)
    rc = cli.main(["render", str(scene_file), "-o", str(tmp_path / "x.exr"),
                   "--stats-json", str(tmp_path / "x.json")])
    assert rc == 130
    assert "cancelled; nothing was written" in capsys.readouterr().err
    assert files(tmp_path) == ["tiny.npz"]
    assert signal.getsignal(signal.SIGINT) is before


def test_failed_write_leaves_files_as_they_were(tmp_path, scene_file, monkeypatch, capsys):
    """A write that fails after the EXR was encoded leaves neither a new file
    nor a temporary one, and an EXR already at the output path is untouched."""
    monkeypatch.setattr(core_render, "render", fake_render([]))
    (tmp_path / "x.exr").write_bytes(b"the previous render")

    def full_disk(path, rgb, exposure=0.0, staged=None):
        raise cli.SceneError(f"cannot write '{path}': No space left on device")
    monkeypatch.setattr(png, "write_png_preview", full_disk)
    rc = cli.main(["render", str(scene_file), "-o", str(tmp_path / "x.exr")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "No space left on device" in err and "Traceback" not in err
    assert files(tmp_path) == ["tiny.npz", "x.exr"]
    assert (tmp_path / "x.exr").read_bytes() == b"the previous render"


def test_internal_error_exit_1_with_traceback(tmp_path, scene_file, monkeypatch, capsys):
    def broken(*a, **k):
        raise ZeroDivisionError("a bug")
    monkeypatch.setattr(core_render, "render", broken)
    assert cli.main(["render", str(scene_file), "-o", str(tmp_path / "x.exr")]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "ZeroDivisionError: a bug" in err
    assert files(tmp_path) == ["tiny.npz"]


# --------------------------------------------------------------------------- render (subprocess)

def test_render_subprocess_writes_valid_exr_png_and_stats(tmp_path, scene_file):
    out = tmp_path / "r.exr"
    r = run("render", scene_file, "-o", out, "--spp", "4", "--threads", "1",
            "--stats-json", tmp_path / "r.json")
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    assert r.stderr.count("material 'glass'") == 1  # the scene's warning, once
    layers = exr.read_exr(out)
    assert set(layers) == {"Combined", *core_render.LAYERS}
    c = layers["Combined"]
    assert c.shape == (H, W, 4) and c.dtype == np.float32
    assert np.isfinite(c).all() and c[..., :3].max() > 0
    np.testing.assert_array_equal(c[..., 3], 1.0)
    np.testing.assert_array_equal(png.read_png(tmp_path / "r.png"), png.to_srgb8(c))
    st = json.loads((tmp_path / "r.json").read_text())
    assert st["settings"]["spp"] == 4 and st["resolution"] == [W, H]
    assert st["scene_counts"]["lights"] == {"area": 1, "point": 1}
    assert str(out) in r.stdout


def test_render_subprocess_ctrl_c_exit_130_nothing_written(tmp_path, scene_file):
    env = dict(os.environ)
    p = subprocess.Popen([sys.executable, "-m", "volcache", "render", str(scene_file),
                          "-o", str(tmp_path / "c.exr"), "--time-budget", "120",
                          "--threads", "1"], stderr=subprocess.PIPE, stdout=subprocess.PIPE,
                         text=True, env=env)
    try:
        line = p.stderr.readline()
        while line and not line.startswith("rendering"):
            line = p.stderr.readline()
        assert line.startswith("rendering"), "the CLI did not announce the render"
        time.sleep(0.5)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err
    assert "nothing was written" in err and "Traceback" not in err
    assert files(tmp_path) == ["tiny.npz"]


class _Stream:
    def __init__(self, tty):
        self.tty, self.text = tty, ""

    def isatty(self):
        return self.tty

    def write(self, s):
        self.text += s

    def flush(self):
        pass


def test_progress_bar_on_a_tty_plain_lines_otherwise(monkeypatch):
    tty = _Stream(True)
    p = cli._Progress(tty, quiet=False)
    p(0.5, "rendering")
    p.done()
    assert tty.text.startswith("\r[" + "#" * 15 + "." * 15 + "]") and " 50.0% rendering" in tty.text
    assert tty.text.endswith("\n")

    monkeypatch.setattr(cli, "PROGRESS_LINE_EVERY", 0.0)
    pipe = _Stream(False)
    p = cli._Progress(pipe, quiet=False)
    p(0.25, "rendering")
    p.done()
    assert pipe.text.startswith("rendering: 25% after 0:00") and "\r" not in pipe.text
    quiet = _Stream(True)
    cli._Progress(quiet, quiet=True)(0.5)
    assert quiet.text == ""


def test_info_and_render_read_a_blend_and_stdout_stays_clean(tmp_path, bpy_empty):
    bpy = bpy_empty
    sc = bpy.context.scene
    sc.render.resolution_x, sc.render.resolution_y, sc.render.resolution_percentage = 24, 16, 100
    cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    cam.location = (0, -4, 1)
    cam.rotation_euler = (1.4, 0, 0)
    sc.collection.objects.link(cam)
    sc.camera = cam
    mesh = bpy.data.meshes.new("plane")
    mesh.from_pydata([(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], [], [(0, 1, 2, 3)])
    sc.collection.objects.link(bpy.data.objects.new("plane", mesh))
    lamp = bpy.data.lights.new("lamp", "POINT")
    lamp.shadow_soft_size = 0.0
    sc.collection.objects.link(bpy.data.objects.new("lamp", lamp))
    path = tmp_path / "s.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))

    r = run("info", path, "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)  # Blender's "Read blend" line must not be on stdout
    assert d["resolution"] == [24, 16]
    assert d["triangles"]["surfaces"] == 2 and d["lights"] == {"point": 1}

    r = run("render", path, "-o", tmp_path / "s.exr", "--spp", "2", "--threads", "1", "-q")
    assert r.returncode == 0, r.stderr
    assert r.stdout == ""  # quiet, and Blender's chatter went to stderr
    assert exr.read_exr(tmp_path / "s.exr")["Combined"].shape == (16, 24, 4)
    assert (tmp_path / "s.png").exists()


def test_scene_and_view_layer_choose_what_is_exported(tmp_path, bpy_empty):
    """--scene and --view-layer pick a .blend's scene and view layer (what
    Blender's -S and the Render properties' view layer pick), and a name the
    file does not have is a clear error that lists the names it has."""
    bpy = bpy_empty
    a = bpy.context.scene
    a.name = "Front"

    def setup(sc, n_planes):
        sc.render.resolution_x, sc.render.resolution_y, sc.render.resolution_percentage = 8, 6, 100
        cam = bpy.data.objects.new(f"cam {sc.name}", bpy.data.cameras.new("cam"))
        cam.location, cam.rotation_euler = (0, -4, 1), (1.4, 0, 0)
        sc.collection.objects.link(cam)
        sc.camera = cam
        sc.collection.objects.link(bpy.data.objects.new(f"lamp {sc.name}",
                                                        bpy.data.lights.new("lamp", "POINT")))
        planes = bpy.data.collections.new(f"planes {sc.name}")
        sc.collection.children.link(planes)
        for i in range(n_planes):
            mesh = bpy.data.meshes.new("plane")
            mesh.from_pydata([(-1, -1, i), (1, -1, i), (1, 1, i), (-1, 1, i)], [], [(0, 1, 2, 3)])
            planes.objects.link(bpy.data.objects.new(f"plane {i}", mesh))
        return planes

    planes = setup(a, 1)
    bare = a.view_layers.new("Bare")
    bare.layer_collection.children[planes.name].exclude = True
    setup(bpy.data.scenes.new("Back"), 3)
    path = tmp_path / "two.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))

    def triangles(*opts):
        r = run("info", path, "--json", *opts)
        assert r.returncode == 0, r.stderr
        return json.loads(r.stdout)["triangles"]["surfaces"]

    assert triangles() == 2                       # the active scene and view layer
    assert triangles("--view-layer", "Bare") == 0
    assert triangles("--scene", "Back") == 6
    assert triangles("--scene", "Back", "--view-layer", "ViewLayer") == 6
    r = run("probe", path, "--at", "0", "0", "0", "--view-layer", "Top")
    assert r.returncode == 2 and "has no view layer 'Top'" in r.stderr, r.stderr

    r = run("render", path, "-o", tmp_path / "bare.exr", "--view-layer", "Bare", "--spp", "1",
            "--threads", "1", "-q", "--no-png")
    assert r.returncode == 0, r.stderr
    assert exr.read_exr(tmp_path / "bare.exr", view_layer="Bare")["Combined"].shape == (6, 8, 4)

    before = files(tmp_path)
    for opts, message in ((["--scene", "Side"], "has no scene 'Side' (its scenes: 'Back', 'Front')"),
                          (["--view-layer", "Top"], "scene 'Front' has no view layer 'Top' "
                                                    "(its view layers: 'ViewLayer', 'Bare')")):
        r = run("render", path, "-o", tmp_path / "x.exr", *opts)
        assert r.returncode == 2 and message in r.stderr, r.stderr
        assert "Traceback" not in r.stderr
    assert files(tmp_path) == before
