"""EXR and PNG output: exact round trips, atomic writes, errors a user sees, and
Blender (the bpy module) reading the files back."""

import os
import pathlib
import struct
import zlib

import numpy as np
import pytest

from volcache.core import exr, png
from volcache.core.errors import SceneError

SAMPLES = pathlib.Path(__file__).resolve().parent.parent / "sample_blends"

H, W = 6, 10
PASSES = ("Surface", "VolumeSingle", "VolumeMultiple")


def make_layers(seed=0):
    rng = np.random.default_rng(seed)
    # values over many octaves, negatives too: a half-float or clamped path
    # would not round-trip bit-exactly
    layers = {"Combined": (rng.standard_normal((H, W, 4)) * 10.0 ** rng.integers(-4, 4, (H, W, 4)))
              .astype(np.float32)}
    for name in PASSES:
        layers[name] = rng.random((H, W, 3)).astype(np.float32) * 100
    layers["Combined"][..., 3] = 1.0
    layers["Combined"][0, 0, :3] = (1.0, 2.0, 3.0)  # a marker in the top-left corner
    return layers


def expected_channel_names(view_layer="ViewLayer"):
    names = {f"{view_layer}.Combined.{c}" for c in "RGBA"}
    names |= {f"{view_layer}.{p}.{c}" for p in PASSES for c in "RGB"}
    return names


@pytest.mark.parametrize("compression", ["zip", "zstd"])
def test_round_trip_is_exact_float32_with_multilayer_names(tmp_path, compression):
    import OpenEXR
    layers = make_layers()
    path = tmp_path / "out.exr"
    exr.write_exr(path, layers, compression=compression, metadata={"volcache.spp": 16})

    with OpenEXR.File(str(path), separate_channels=True) as f:
        hdr, ch = f.header(), f.channels()
        assert set(ch) == expected_channel_names()
        assert all(c.type() == OpenEXR.FLOAT for c in ch.values())
        want = {"zip": OpenEXR.ZIP_COMPRESSION, "zstd": OpenEXR.ZSTD_COMPRESSION}[compression]
        assert hdr["compression"] == want
        assert hdr["volcache.spp"] == 16
        # row 0 = top in the file (increasing y) as in memory
        assert hdr["lineOrder"] == OpenEXR.INCREASING_Y
        assert ch["ViewLayer.Combined.B"].pixels[0, 0] == 3.0

    back = exr.read_exr(path)
    assert set(back) == set(layers)
    for name, img in layers.items():
        assert back[name].dtype == np.float32 and back[name].shape == img.shape
        np.testing.assert_array_equal(back[name], img)


def test_view_layer_name_with_dots_and_float64_input(tmp_path, bpy_empty):
    img = np.linspace(0, 1, H * W * 3).reshape(H, W, 3)  # float64
    exr.write_exr(tmp_path / "a.exr", {"Combined": np.dstack([img, np.ones((H, W))]),
                                       "Surface": img}, view_layer="View Layer.001")
    back = exr.read_exr(tmp_path / "a.exr")
    np.testing.assert_array_equal(back["Surface"], img.astype(np.float32))
    assert exr.read_exr(tmp_path / "a.exr", view_layer="View Layer.001").keys() == back.keys()
    with pytest.raises(SceneError, match="no view layer 'ViewLayer'"):
        exr.read_exr(tmp_path / "a.exr", view_layer="ViewLayer")
    # Blender splits the name as we do (Blender names duplicated layers so)
    img = bpy_empty.data.images.load(str(tmp_path / "a.exr"))
    len(img.pixels)
    tree = bpy_empty.data.node_groups.new("volcache_exr_test", "CompositorNodeTree")
    node = tree.nodes.new("CompositorNodeImage")
    node.image = img
    assert node.layer == "View Layer.001" and "Surface" in [o.name for o in node.outputs]
    bpy_empty.data.node_groups.remove(tree)


def test_bad_names_and_shapes_are_refused(tmp_path):
    img = np.zeros((H, W, 3), np.float32)
    with pytest.raises(SceneError, match="pass name 'A.B'"):
        exr.write_exr(tmp_path / "a.exr", {"A.B": img})
    with pytest.raises(SceneError, match="compression 'lzw'.*zip"):
        exr.write_exr(tmp_path / "a.exr", {"Surface": img}, compression="lzw")
    with pytest.raises(ValueError, match="4x3 pixels"):
        exr.write_exr(tmp_path / "a.exr", {"Surface": img, "Other": np.zeros((3, 4, 3))})
    assert os.listdir(tmp_path) == []


def _fail_mid_write(exc):
    def encode(OpenEXR, header, channels, tmp):
        with open(tmp, "wb") as f:
            f.write(b"v/1\x01" + b"\0" * 100)  # the start of an EXR, then the failure
        raise exc
    return encode


@pytest.mark.parametrize("exc, expected", [(RuntimeError("disk full"), SceneError),
                                           (OSError(28, "No space left on device"), SceneError),
                                           (KeyboardInterrupt(), KeyboardInterrupt)])
def test_failed_write_leaves_no_file_and_no_temp(tmp_path, monkeypatch, exc, expected):
    layers = make_layers()
    monkeypatch.setattr(exr, "_encode", _fail_mid_write(exc))
    with pytest.raises(expected) as e:
        exr.write_exr(tmp_path / "new.exr", layers)
    if expected is SceneError:
        assert "new.exr" in str(e.value)
    assert os.listdir(tmp_path) == []

    # an existing file is left as it was
    monkeypatch.undo()
    exr.write_exr(tmp_path / "old.exr", layers)
    before = (tmp_path / "old.exr").read_bytes()
    monkeypatch.setattr(exr, "_encode", _fail_mid_write(exc))
    with pytest.raises(expected):
        exr.write_exr(tmp_path / "old.exr", make_layers(1))
    assert (tmp_path / "old.exr").read_bytes() == before
    assert os.listdir(tmp_path) == ["old.exr"]


def test_unwritable_destination_raises_scene_error_naming_the_path(tmp_path):
    layers = make_layers()
    missing = tmp_path / "no" / "such" / "out.exr"
    with pytest.raises(SceneError, match=r"cannot write '.*no/such/out\.exr'.*does not exist|"
                                         r"cannot write '.*no/such/out\.exr'.*No such file"):
        exr.write_exr(missing, layers)
    (tmp_path / "afile").write_text("x")
    with pytest.raises(SceneError, match="afile/out.exr"):
        exr.write_exr(tmp_path / "afile" / "out.exr", layers)
    with pytest.raises(SceneError, match="Is a directory"):
        exr.write_exr(tmp_path, layers)
    ro = tmp_path / "readonly"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if os.access(ro, os.W_OK):  # root ignores permissions
            pytest.skip("running with permission to write anywhere")
        with pytest.raises(SceneError, match="readonly/out.exr"):
            exr.write_exr(ro / "out.exr", layers)
    finally:
        ro.chmod(0o700)
    assert sorted(os.listdir(tmp_path)) == ["afile", "readonly"] and os.listdir(ro) == []


def test_new_file_permissions_follow_the_umask(tmp_path):
    exr.write_exr(tmp_path / "a.exr", make_layers())
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "a.exr").stat().st_mode & 0o777 == 0o666 & ~umask


# --------------------------------------------------------------------------- Blender

def test_blender_reads_the_passes_back(tmp_path, bpy_empty):
    """Blender sees a multilayer image with our passes (image + compositor Image
    node), and a RenderEngine's result.load_from_file gets every pixel value.
    A plain RGBA file is the negative control: it loads as zeros."""
    bpy = bpy_empty
    layers = make_layers()
    path = str(tmp_path / "ml.exr")
    exr.write_exr(path, layers)
    plain = str(tmp_path / "plain.exr")
    import OpenEXR
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {"RGBA": layers["Combined"]}).write(plain)

    img = bpy.data.images.load(path)
    len(img.pixels)  # loading is lazy; touching the buffer reads the file
    assert img.type == "MULTILAYER"
    tree = bpy.data.node_groups.new("volcache_exr_test", "CompositorNodeTree")
    node = tree.nodes.new("CompositorNodeImage")
    node.image = img
    assert node.layer == "ViewLayer"
    assert {"Combined", *PASSES} <= {o.name for o in node.outputs}
    bpy.data.node_groups.remove(tree)

    got = {}

    class Engine(bpy.types.RenderEngine):
        bl_idname = "VOLCACHE_EXR_READBACK_TEST"
        bl_label = "EXR read-back test"

        def render(self, depsgraph):
            for name in PASSES:
                self.add_pass(name, 3, "RGB")
            for key, f in (("ml", path), ("plain", plain)):
                result = self.begin_result(0, 0, W, H)
                result.load_from_file(f)
                got[key] = {p.name: np.array(p.rect[:], np.float32)
                            for p in result.layers[0].passes}
                self.end_result(result, cancel=True)

    bpy.utils.register_class(Engine)
    try:
        sc = bpy.context.scene
        sc.render.engine = Engine.bl_idname
        sc.render.resolution_x, sc.render.resolution_y = W, H
        sc.render.resolution_percentage = 100
        cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
        sc.collection.objects.link(cam)
        sc.camera = cam
        bpy.ops.render.render()
    finally:
        bpy.utils.unregister_class(Engine)

    for name, want in layers.items():
        rect = got["ml"][name]  # (W*H, C), row 0 at the bottom
        np.testing.assert_array_equal(rect.reshape(H, W, -1)[::-1], want)
    assert not got["plain"]["Combined"].any()


# --------------------------------------------------------------------------- PNG

def parse_png(data):
    """Independent of png.read_png: chunks with CRCs checked, IDAT inflated,
    filter type 0 rows (what the writer promises)."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, chunks = 8, []
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        kind, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + n]
        (crc,) = struct.unpack(">I", data[pos + 8 + n:pos + 12 + n])
        assert crc == zlib.crc32(kind + body), kind
        chunks.append((kind, body))
        pos += 12 + n
    assert pos == len(data)
    kinds = [k for k, _ in chunks]
    assert kinds[0] == b"IHDR" and kinds[-1] == b"IEND" and b"sRGB" in kinds
    w, h, depth, ctype, comp, filt, inter = struct.unpack(">IIBBBBB", chunks[0][1])
    assert (depth, ctype, comp, filt, inter) == (8, 2, 0, 0, 0)
    raw = np.frombuffer(zlib.decompress(b"".join(b for k, b in chunks if k == b"IDAT")),
                        np.uint8).reshape(h, 1 + 3 * w)
    assert (raw[:, 0] == 0).all()
    return raw[:, 1:].reshape(h, w, 3)


def srgb_reference(x):
    x = np.clip(np.nan_to_num(np.asarray(x, np.float64), nan=0.0), 0, 1)
    y = np.where(x <= 0.0031308, x * 12.92, 1.055 * x ** (1 / 2.4) - 0.055)
    return np.round(y * 255).astype(int)


def test_png_preview_is_valid_srgb(tmp_path, bpy_empty):
    rng = np.random.default_rng(3)
    lin = rng.random((H, W, 4)).astype(np.float32) ** 3  # many dark values
    lin[0, :6, 0] = (-1.0, 0.0, 0.001, 0.0031308, 2.5, np.nan)  # clamp, linear toe, NaN
    path = tmp_path / "p.png"
    png.write_png_preview(path, lin)

    px = parse_png(path.read_bytes())
    assert px.shape == (H, W, 3)
    want = srgb_reference(lin[..., :3])
    np.testing.assert_array_equal(px, want)
    assert list(px[0, :6, 0]) == [0, 0, 3, 10, 255, 0]  # 0.001 -> 3 (a gamma 2.2 gives 11)
    np.testing.assert_array_equal(png.read_png(path), px)

    # exposure scales the linear values before encoding
    png.write_png_preview(tmp_path / "e.png", lin, exposure=1.0)
    np.testing.assert_array_equal(png.read_png(tmp_path / "e.png"), srgb_reference(2 * lin[..., :3]))

    # Blender decodes it to the same bytes (its pixels are bottom row first)
    img = bpy_empty.data.images.load(str(path))
    bl = np.array(img.pixels[:], np.float32).reshape(H, W, 4)[::-1, :, :3]
    np.testing.assert_array_equal(np.round(bl * 255).astype(int), px)


def test_png_unwritable_folder_and_failed_write(tmp_path, monkeypatch):
    img = np.zeros((H, W, 3))
    with pytest.raises(SceneError, match="missing/p.png"):
        png.write_png_preview(tmp_path / "missing" / "p.png", img)

    def boom(*a, **k):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(png, "encode_png", lambda img8: b"\x89PNG")
    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(SceneError, match="No space left"):
        png.write_png_preview(tmp_path / "p.png", img)
    assert os.listdir(tmp_path) == []


def test_reads_every_part_of_a_blender_multilayer_file(tmp_path):
    """Blender 5 writes a multilayer EXR as one part per pass: all of them
    must come back, each equal to what OpenEXR reads from its own part."""
    import OpenEXR
    import bpy
    bpy.ops.wm.open_mainfile(filepath=str(SAMPLES / "fog_box.blend"))
    sc, vl = bpy.context.scene, bpy.context.view_layer
    sc.render.engine = "CYCLES"
    sc.cycles.samples, sc.cycles.device = 2, "CPU"
    sc.render.resolution_percentage = 5
    vl.cycles.use_pass_volume_direct = vl.cycles.use_pass_volume_indirect = True
    ims = sc.render.image_settings
    ims.media_type = "MULTI_LAYER_IMAGE"
    ims.file_format, ims.color_depth = "OPEN_EXR_MULTILAYER", "32"
    sc.render.filepath = str(tmp_path / "cycles.exr")
    try:
        bpy.ops.render.render(write_still=True)
    finally:
        bpy.ops.wm.read_homefile(use_empty=True)   # leave no sample scene to later tests
    path, layer = str(tmp_path / "cycles.exr"), "ViewLayer"
    with OpenEXR.File(path, separate_channels=True) as f:
        assert len(f.parts) > 1      # the case this test is about
        want = {n: np.asarray(c.pixels) for p in f.parts for n, c in p.channels.items()}
    back = exr.read_exr(path)
    assert {"Combined", "Volume Direct", "Volume Indirect"} <= set(back)
    np.testing.assert_array_equal(back["Volume Direct"][..., 0], want[f"{layer}.Volume Direct.R"])
    assert back["Combined"].shape[-1] == 4 and back["Volume Direct"].shape[-1] == 3
