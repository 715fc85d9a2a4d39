"""Cache records as Empties: one sphere Empty per record, shaped like its
valid region.

A record has `position` (N, 3), `axes` (N, 3, 3) whose columns are the unit
axes of its ellipsoid, and `radii` (N, 3) the semi-axes along them. An Empty
with display type SPHERE and size 1 is the unit sphere; its world matrix
translation x axes x diag(radii) makes it that ellipsoid.

Speed: objects are created in a loop (bpy.data.objects.new is cheap) but
their transforms are written in one `foreach_set` per property.
`matrix_world` cannot be written that way (foreach_set stores the raw
array, and the next depsgraph evaluation rebuilds it from location, rotation
and scale), so the matrix is decomposed in NumPy into location, XYZ Euler
rotation and scale, which are stored properties. Removal is one
`bpy.data.batch_remove`.
"""

import numpy as np

import bpy

COLLECTIONS = {"single": "VolCache Single", "multiple": "VolCache Multiple"}
PREFIX = {"single": "VCs", "multiple": "VCm"}
ROOT_COLLECTION = "VolCache Records"
TAG = "volcache_record"  # custom property marking objects we own


def subsample(n, max_count, seed=0):
    """Indices of at most `max_count` of `n` records, drawn uniformly without
    replacement (reproducibly), in increasing order."""
    if n <= max_count:
        return np.arange(n)
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n, size=max_count, replace=False))


def proper_axes(axes):
    """Axes as rotation matrices: a reflected frame (det < 0) gets its third
    column negated, which leaves the ellipsoid unchanged."""
    a = np.array(axes, dtype=np.float64).reshape(-1, 3, 3)
    flip = np.linalg.det(a) < 0
    a[flip, :, 2] *= -1
    return a


def euler_xyz(rot):
    """Rotation matrices (N, 3, 3) -> Blender XYZ Euler angles (N, 3), such that
    R = Rz(z) Ry(y) Rx(x) (Blender's mat3_normalized_to_eul2, first branch)."""
    r = np.asarray(rot, dtype=np.float64)
    cy = np.hypot(r[:, 0, 0], r[:, 1, 0])
    ok = cy > 16 * np.finfo(np.float32).eps
    x = np.where(ok, np.arctan2(r[:, 2, 1], r[:, 2, 2]), np.arctan2(-r[:, 1, 2], r[:, 1, 1]))
    y = np.arctan2(-r[:, 2, 0], cy)
    z = np.where(ok, np.arctan2(r[:, 1, 0], r[:, 0, 0]), 0.0)
    return np.stack([x, y, z], axis=1)


def record_matrices(position, axes, radii):
    """(N, 4, 4) world matrices translation x axes x diag(radii)."""
    p = np.asarray(position, np.float64).reshape(-1, 3)
    m = np.zeros((len(p), 4, 4))
    m[:, :3, :3] = np.asarray(axes, np.float64).reshape(-1, 3, 3) * np.asarray(radii, np.float64).reshape(-1, 1, 3)
    m[:, :3, 3] = p
    m[:, 3, 3] = 1
    return m


def _collection(scene, kind, create):
    name = COLLECTIONS[kind]
    coll = bpy.data.collections.get(name)
    if coll is None and create:
        coll = bpy.data.collections.new(name)
        coll[TAG] = kind
    if coll is not None and create:
        root = bpy.data.collections.get(ROOT_COLLECTION)
        if root is None:
            root = bpy.data.collections.new(ROOT_COLLECTION)
            root[TAG] = "root"
        if root.name not in scene.collection.children:
            scene.collection.children.link(root)
        if coll.name not in root.children:
            root.children.link(coll)
    return coll


def clear_records(kinds=("single", "multiple")):
    """Remove the record Empties of `kinds` and their collections. Returns the
    number of objects removed."""
    ids = []
    n = 0
    for kind in kinds:
        coll = bpy.data.collections.get(COLLECTIONS[kind])
        if coll is None:
            continue
        objs = [o for o in coll.objects if o.get(TAG)]
        n += len(objs)
        ids.extend(objs)
        ids.append(coll)
    root = bpy.data.collections.get(ROOT_COLLECTION)
    if root is not None and all(c in ids for c in root.children) and not root.objects:
        ids.append(root)
    if ids:
        bpy.data.batch_remove(ids)
    return n


def show_records(scene, kind, records, max_count):
    """Show one sphere Empty per record of `records` (or of a uniform subset of
    `max_count`) in the collection for `kind` ("single" or "multiple"),
    replacing what was shown before. Returns (shown, total).

    Empties left from an earlier run are reused and only the surplus is
    deleted: Blender's object deletion grows with the square of the count
    (5,000 in 0.2 s, 10,000 in 1 s, 20,000 in 10 s here; bench/bench_empties.py),
    transforms do not. The k-th Empty is named `<prefix>.<k>` and carries the
    index of its record in the custom property `volcache_index`."""
    if kind not in COLLECTIONS:
        raise ValueError(f"unknown cache kind {kind!r}")
    position = np.asarray(records.position, np.float64).reshape(-1, 3)
    axes = np.asarray(records.axes, np.float64).reshape(-1, 3, 3)
    radii = np.asarray(records.radii, np.float64).reshape(-1, 3)
    total = len(position)
    if len(axes) != total or len(radii) != total:
        raise ValueError("records: position, axes and radii differ in length")
    idx = subsample(total, max(int(max_count), 0))
    n = len(idx)
    coll = _collection(scene, kind, create=True)
    _evict_foreign(scene, coll)
    objs = list(coll.objects)
    if len(objs) > n:
        bpy.data.batch_remove(objs[n:])
        del objs[n:]
    reused = len(objs)
    ids = idx.tolist()
    for k, o in enumerate(objs):
        o["volcache_index"] = ids[k]
        if o.empty_display_type != 'SPHERE':
            o.empty_display_type = 'SPHERE'
        if o.rotation_mode != 'XYZ':
            o.rotation_mode = 'XYZ'
        # foreach_set below writes stored values without RNA updates: tag
        # reused objects so the depsgraph rebuilds their matrices
        o.update_tag(refresh={'OBJECT'})
    prefix = PREFIX[kind]
    new = bpy.data.objects.new
    link = coll.objects.link
    for k in range(reused, n):
        o = new(f"{prefix}.{k:06d}", None)
        o.empty_display_type = 'SPHERE'
        o[TAG] = kind
        o["volcache_index"] = ids[k]
        link(o)
        objs.append(o)
    coll["volcache_total"] = total
    coll["volcache_shown"] = n
    if n:
        # coll.objects lists the objects in link order, which is objs' order
        rot = proper_axes(axes[idx])
        co = coll.objects
        co.foreach_set("location", position[idx].astype(np.float32).ravel())
        co.foreach_set("rotation_euler", euler_xyz(rot).astype(np.float32).ravel())
        co.foreach_set("scale", radii[idx].astype(np.float32).ravel())
        co.foreach_set("empty_display_size", np.ones(n, np.float32))
    return n, total


def _evict_foreign(scene, coll):
    """Objects a user moved into a records collection are not ours to
    transform or delete: move them to the scene's own collection."""
    for o in [o for o in coll.objects if not o.get(TAG)]:
        if len(o.users_collection) == 1:
            scene.collection.objects.link(o)
        coll.objects.unlink(o)


def records_in_scene(kind):
    """World matrices (N, 4, 4) of the Empties shown for `kind` (for tests)."""
    coll = bpy.data.collections.get(COLLECTIONS[kind])
    if coll is None:
        return np.zeros((0, 4, 4))
    return np.array([np.array(o.matrix_world) for o in coll.objects])
