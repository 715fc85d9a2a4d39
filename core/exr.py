"""Multilayer OpenEXR output that Blender reads back as render passes.

`write_exr(path, layers, view_layer="ViewLayer", compression="zip", metadata=None)`
writes float32 images (row 0 = top) as channels `<view_layer>.<Pass>.R/G/B(/A)`,
the names Blender's multilayer reader (`Image.type == 'MULTILAYER'`,
`RenderResult.load_from_file`) maps onto passes; a plain `R/G/B/A` file would
load into a render result as zeros. The file is written next to its
destination under a temporary name and moved into place with `os.replace`, so
an interrupted write never leaves a half file at `path`.

`read_exr(path, view_layer=None) -> {pass name: (H, W, C) float32}` is the
inverse (it also reads a plain RGB(A) file as {"Combined": ...}).

The `OpenEXR` package is imported when a function runs, not at import time,
so importing this module never fails where the package is missing.
"""

from __future__ import annotations

import json
import os
import secrets

import numpy as np

from .errors import SceneError

COMPRESSIONS = ("zip", "zstd", "none")

# Channel suffixes per number of components, in the order Blender writes them.
_SUFFIXES = {3: "RGB", 4: "RGBA"}
_ORDER = {c: i for i, c in enumerate("RGBAXYZWUV")}


def _openexr():
    try:
        import OpenEXR
    except ImportError:  # pragma: no cover - the venv always has it
        raise SceneError("writing OpenEXR files needs the 'OpenEXR' Python package "
                         "(pip install OpenEXR)") from None
    return OpenEXR


def _compression(OpenEXR, name):
    table = {"zip": OpenEXR.ZIP_COMPRESSION, "zstd": OpenEXR.ZSTD_COMPRESSION,
             "none": OpenEXR.NO_COMPRESSION}
    try:
        return table[str(name).lower()]
    except KeyError:
        raise SceneError(f"EXR compression '{name}' is not supported "
                         f"(choose one of: {', '.join(COMPRESSIONS)})") from None


def _header_value(v):
    # OpenEXR attributes are typed; strings and numbers map directly, anything
    # else (lists, dicts, bools) is stored as its JSON text.
    if isinstance(v, str):
        return v
    if isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool):
        return float(v) if isinstance(v, (float, np.floating)) else int(v)
    return json.dumps(v, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))


def _channels(layers, view_layer):
    if not layers:
        raise ValueError("write_exr needs at least one layer")
    # Blender splits <layer>.<pass>.<channel> at the last two dots, so a view
    # layer may be called "View Layer.001" but a pass name may hold no dot
    if not view_layer:
        raise SceneError("the view layer name for the EXR must not be empty")
    shape = None
    out = {}
    for name, img in layers.items():
        if not name or "." in name:
            raise SceneError(f"pass name '{name}' must be non-empty and contain no '.'")
        a = np.asarray(img)
        if a.ndim != 3 or a.shape[2] not in _SUFFIXES:
            raise ValueError(f"layer '{name}': expected an (H, W, 3) or (H, W, 4) image, "
                             f"got shape {a.shape}")
        if shape is None:
            shape = a.shape[:2]
        elif a.shape[:2] != shape:
            raise ValueError(f"layer '{name}' is {a.shape[1]}x{a.shape[0]} pixels, "
                             f"the others {shape[1]}x{shape[0]}")
        for i, c in enumerate(_SUFFIXES[a.shape[2]]):
            out[f"{view_layer}.{name}.{c}"] = np.ascontiguousarray(a[:, :, i], dtype=np.float32)
    return out


def _encode(OpenEXR, header, channels, tmp):
    """Encode the image into `tmp` (a separate function so tests can make it fail)."""
    OpenEXR.File(header, channels).write(tmp)


def atomic_write(path, write, suffix, staged=None):
    """Call `write(tmp)` for a temporary file in `path`'s folder, then move it to
    `path`. Any failure removes the temporary file; OS errors become a
    SceneError naming `path`. Shared by the EXR, PNG and JSON writers.

    With a `Staged` list the move is deferred to `staged.commit()`, so several
    outputs appear together or not at all and files already at their paths
    stay as they were until then."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    # O_EXCL with mode 0666 (not mkstemp's 0600) so the result gets the
    # permissions the umask gives any new file
    tmp = os.path.join(folder, f".{os.path.basename(path)}.{os.getpid()}."
                               f"{secrets.token_hex(4)}.tmp{suffix}")
    try:
        os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
    except OSError as e:
        raise SceneError(f"cannot write '{path}': {e.strerror or e} "
                         f"(is the folder '{folder}' there and writable?)") from None
    try:
        write(tmp)
        if staged is None:
            os.replace(tmp, path)
        else:
            staged.append((tmp, path))
    except BaseException as e:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(e, OSError):
            raise SceneError(f"cannot write '{path}': {e.strerror or e}") from None
        if isinstance(e, RuntimeError):  # OpenEXR reports I/O failures as RuntimeError
            raise SceneError(f"cannot write '{path}': {e}") from None
        raise


class Staged(list):
    """Outputs written under temporary names, moved into place together."""

    def commit(self):
        for tmp, path in self:
            try:
                os.replace(tmp, path)
            except OSError as e:
                self.discard()
                raise SceneError(f"cannot write '{path}': {e.strerror or e}") from None
        self.clear()

    def discard(self):
        for tmp, _ in self:
            try:
                os.unlink(tmp)
            except OSError:
                pass
        self.clear()


def write_exr(path, layers, view_layer="ViewLayer", compression="zip", metadata=None,
              staged=None):
    """Write `layers` {pass name: (H, W, 3|4) float image, row 0 = top} as a
    float32 multilayer EXR at `path`. `metadata` {name: str | number | other}
    become header attributes (other values as JSON text).

    `compression`: "zip" (default), "zstd" or "none". Blender 5.0.1 cannot
    decode ZSTD (its OpenEXR predates it; checked here: "Unable to run
    decoder" and wrong pixels), so use it only for files read outside Blender."""
    OpenEXR = _openexr()
    header = {"compression": _compression(OpenEXR, compression),
              "type": OpenEXR.scanlineimage}
    for k, v in (metadata or {}).items():
        if k in ("channels", "compression", "type", "dataWindow", "displayWindow"):
            raise ValueError(f"metadata key '{k}' is reserved by OpenEXR")
        header[str(k)] = _header_value(v)
    channels = _channels(layers, view_layer)
    atomic_write(path, lambda tmp: _encode(OpenEXR, header, channels, tmp), ".exr", staged)


def _open(path, **kw):
    OpenEXR = _openexr()
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise SceneError(f"EXR file '{path}' does not exist")
    try:
        return OpenEXR.File(path, **kw)
    except Exception as e:
        raise SceneError(f"'{path}' is not a readable OpenEXR file: {e}") from None


def read_exr(path, view_layer=None):
    """{pass name: (H, W, C) float32, row 0 = top} from an EXR written by
    `write_exr` (or by Blender). `view_layer` picks one view layer when the
    file has several; a plain R/G/B(/A) file reads as {"Combined": ...}.
    Every part of a multi-part file is read: Blender 5 writes one part per
    pass, and the first part alone holds only Combined."""
    with _open(path, separate_channels=True) as f:
        ch = {n: np.asarray(c.pixels, np.float32)
              for part in f.parts for n, c in part.channels.items()}
    groups = {}
    for name, px in ch.items():
        parts = name.rsplit(".", 2)
        if len(parts) == 3:
            layer, pas, c = parts
        elif len(parts) == 2:  # <pass>.<channel> without a view layer
            layer, (pas, c) = "", parts
        else:
            layer, pas, c = "", "Combined", parts[0]
        groups.setdefault(layer, {}).setdefault(pas, {})[c] = px
    if view_layer is None:
        if len(groups) > 1:
            raise SceneError(f"'{path}' has view layers {sorted(groups)}; name one")
        view_layer = next(iter(groups))
    if view_layer not in groups:
        raise SceneError(f"'{path}' has no view layer '{view_layer}' "
                         f"(it has: {', '.join(sorted(groups))})")
    out = {}
    for pas, comps in groups[view_layer].items():
        keys = sorted(comps, key=lambda c: (_ORDER.get(c, 99), c))
        out[pas] = np.stack([comps[k] for k in keys], axis=-1)
    return out


def read_exr_metadata(path):
    """The header attributes of an EXR (first part) as a dict."""
    with _open(path, header_only=True) as f:
        return dict(f.header())
