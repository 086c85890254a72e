"""Writing a simulation out: an animated glTF of the skinned meshes, mesh sequences (OBJ, PLY),
USD, particle states (.npz), ``summary.json`` and the previews.

Axes
----
opsim's world is z-up. glTF is y-up by its specification: a point (x, y, z) of opsim is
written as (x, z, −y) (:func:`z_up_to_y_up`, a rotation of −90° about x) and a glTF file read
in is mapped back by the inverse (:func:`y_up_to_z_up`), so a round trip is the identity.
OBJ, PLY and USD files are written z-up (USD with ``upAxis = "Z"``), like opsim's input meshes.

glTF (``.glb``), ``mode="skin"`` (default)
------------------------------------------
A real glTF skin, the same linear blend skinning opsim computes
(:class:`opsim.skinning.Skin`): one joint per particle that influences the mesh (surface
particles only), the rest mesh once with ``JOINTS_0`` / ``WEIGHTS_0`` (opsim's k ≤ 4 weights
per vertex — the format's 4 influences per vertex hold them exactly, so nothing is truncated),
inverse bind matrices from the particles' rest frames, and one translation and one rotation
channel per joint (linear interpolation, spherical for rotations). Joint j's frame at time t is
T(x_j) R_j, so a vertex moves to Σ w_j (x_j + R_j R̄_jᵀ (v̄ − x̄_j)), exactly opsim's skinning at
every recorded frame (to float32 precision).

glTF, ``mode="morph"``
----------------------
Frame 0 is the mesh itself; every frame f is a morph target (position and normal differences
from frame 0), and one animation drives the morph weights (weight vector e_f at time t_f,
linear in between). Larger (a full copy of the mesh per frame) but needs no skinning support.

``particles.npz``
-----------------
``times`` (F,), ``positions`` (F, N, 3), ``orientations`` (F, N, 4) (x, y, z, w),
``velocities`` (F, N, 3), and per particle ``rest_positions``, ``masses``, ``radii``,
``pinned``; per body ``body_names``, ``body_start``, ``body_count``; per frame arrays float32,
the others float64.
"""

from __future__ import annotations

import json
import math
import os
import struct
from pathlib import Path

import numpy as np

__all__ = [
    "GLTF_MODES",
    "MESH_SEQUENCE_FORMATS",
    "finite_json",
    "skin_influences",
    "summary",
    "vertex_normals",
    "write_glb",
    "write_json",
    "write_mesh_sequence",
    "write_npz",
    "write_ply_frames",
    "write_previews",
    "write_usd",
    "y_up_to_z_up",
    "z_up_to_y_up",
]

GLTF_MODES = ("skin", "morph")
MESH_SEQUENCE_FORMATS = ("obj", "ply")

#: opsim (z-up) → glTF (y-up): (x, y, z) ↦ (x, z, −y), a rotation of −90° about x.
Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def z_up_to_y_up(v: np.ndarray) -> np.ndarray:
    """(…, 3) z-up coordinates → glTF's y-up: (x, y, z) ↦ (x, z, −y)."""
    v = np.asarray(v)
    return np.stack([v[..., 0], v[..., 2], -v[..., 1]], axis=-1)


def y_up_to_z_up(v: np.ndarray) -> np.ndarray:
    """(…, 3) y-up coordinates (glTF) → opsim's z-up: (x, y, z) ↦ (x, −z, y); the inverse of
    :func:`z_up_to_y_up`."""
    v = np.asarray(v)
    return np.stack([v[..., 0], -v[..., 2], v[..., 1]], axis=-1)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals, (V, 3)."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.where(norm > 0, norm, 1.0)


def write_npz(path, built, rec) -> Path:
    """Particle states over time (see the module doc)."""
    w = built.world
    hs = built.handles
    np.savez_compressed(
        path,
        times=rec["times"],
        positions=rec["positions"].astype(np.float32),
        orientations=rec["orientations"].astype(np.float32),
        velocities=rec["velocities"].astype(np.float32),
        rest_positions=w.rest_positions,
        masses=w.masses,
        radii=w.radii,
        pinned=w.pinned,
        body_names=np.array([h.body.name for h in hs]),
        body_start=np.array([h.start for h in hs]),
        body_count=np.array([h.count for h in hs]),
        dt=built.scene.dt,
    )
    return Path(path)


def skin_influences(indices, weights, max_influences: int = 4):
    """The glTF form of skinning weights: keep each vertex's ``max_influences`` largest
    weights, renormalise, and number the particles used as joints 0..J−1.

    Returns ``(joints (V, 4) uint8 | uint16, weights (V, 4) float32, used (J,) particle
    indices, truncation)``: ``truncation`` is the largest weight a vertex lost before
    renormalising (0 when no vertex had more than ``max_influences`` non-zero weights — always
    the case for opsim's skins, which have k ≤ 4). Rows of ``weights`` sum to 1 to float32
    rounding; an unused slot has weight 0 and joint 0.
    """
    ind = np.asarray(indices, np.int64)
    w = np.asarray(weights, float)
    if ind.shape != w.shape or ind.ndim != 2:
        raise ValueError(f"indices and weights: expected equal (V, K) shapes, got {ind.shape}")
    k = min(int(max_influences), ind.shape[1])
    order = np.argsort(-w, axis=1, kind="stable")[:, :k]
    kw = np.take_along_axis(w, order, 1)
    ki = np.take_along_axis(ind, order, 1)
    total = w.sum(1)
    kept = kw.sum(1)
    if np.any(kept <= 0):
        raise ValueError("weights: a vertex has no positive weight")
    truncation = float(np.max(1.0 - kept / total)) if w.shape[1] > k else 0.0
    kw = kw / kept[:, None]
    pad = 4 - k
    if pad:
        kw = np.pad(kw, ((0, 0), (0, pad)))
        ki = np.pad(ki, ((0, 0), (0, pad)))
    live = kw > 0
    used = np.unique(ki[live])
    joints = np.where(live, np.searchsorted(used, ki), 0)
    w32 = np.where(live, kw, 0.0).astype(np.float32)
    # the largest weight absorbs the float32 rounding of the others: rows sum to 1
    w32[:, 0] = np.float32(1.0) - w32[:, 1:].sum(1, dtype=np.float32)
    dtype = np.uint8 if len(used) <= 256 else np.uint16
    return joints.astype(dtype), w32, used, truncation


# glTF constants
_FLOAT, _UINT, _USHORT, _UBYTE = 5126, 5125, 5123, 5121
_ARRAY, _ELEMENTS = 34962, 34963
_COMP = {np.dtype(np.float32): _FLOAT, np.dtype(np.uint32): _UINT}
_COMP.update({np.dtype(np.uint16): _USHORT, np.dtype(np.uint8): _UBYTE})
_TYPES = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4", 16: "MAT4"}
_MAX_JOINTS = 65535


class _Glb:
    """Accumulates a glTF binary buffer, its buffer views and accessors."""

    def __init__(self):
        self.blob = bytearray()
        self.views: list = []
        self.accessors: list = []

    def view(self, arr: np.ndarray, target=None) -> int:
        arr = np.ascontiguousarray(arr)
        while len(self.blob) % 4:
            self.blob.append(0)
        v = {"buffer": 0, "byteOffset": len(self.blob), "byteLength": int(arr.nbytes)}
        if target is not None:
            v["target"] = target
        self.blob.extend(arr.tobytes())
        self.views.append(v)
        return len(self.views) - 1

    def accessor(self, view, dtype, count, ncomp, *, offset=0, data=None) -> int:
        a = {
            "bufferView": view,
            "componentType": _COMP[np.dtype(dtype)],
            "count": int(count),
            "type": _TYPES[ncomp],
        }
        if offset:
            a["byteOffset"] = int(offset)
        if data is not None:
            flat = np.asarray(data).reshape(int(count), -1)
            a["min"] = _floats(flat.min(0))
            a["max"] = _floats(flat.max(0))
        self.accessors.append(a)
        return len(self.accessors) - 1

    def add(self, arr: np.ndarray, *, target=None, minmax=False) -> int:
        arr = np.ascontiguousarray(arr)
        ncomp = 1 if arr.ndim == 1 else int(np.prod(arr.shape[1:]))
        v = self.view(arr, target)
        return self.accessor(
            v,
            arr.dtype,
            arr.shape[0],
            ncomp,
            data=arr.reshape(arr.shape[0], -1) if minmax else None,
        )

    def save(self, path, gltf: dict) -> Path:
        gltf["accessors"] = self.accessors
        gltf["bufferViews"] = self.views
        gltf["buffers"] = [{"byteLength": len(self.blob)}]
        text = json.dumps(gltf, separators=(",", ":"), allow_nan=False).encode("utf-8")
        text += b" " * (-len(text) % 4)
        blob = bytes(self.blob) + b"\0" * (-len(self.blob) % 4)
        total = 12 + 8 + len(text) + 8 + len(blob)
        with open(os.fspath(path), "wb") as f:
            f.write(struct.pack("<III", 0x46546C67, 2, total))
            f.write(struct.pack("<II", len(text), 0x4E4F534A))
            f.write(text)
            f.write(struct.pack("<II", len(blob), 0x004E4942))
            f.write(blob)
        return Path(path)


def _floats(a) -> list:
    """Plain floats, rounded to float32's 9 significant digits (shorter JSON)."""
    return [float(f"{float(x):.9g}") for x in np.asarray(a).ravel()]


def _quat_y_up(q: np.ndarray) -> np.ndarray:
    """(…, 4) rotations (x, y, z, w) of opsim's frame → glTF's: M R Mᵀ, unit length."""
    q = np.asarray(q, float)
    out = np.concatenate([z_up_to_y_up(q[..., :3]), q[..., 3:]], axis=-1)
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def _continuous(q: np.ndarray) -> np.ndarray:
    """(F, J, 4) quaternions with signs chosen so consecutive frames are on the same side
    (interpolation then takes the short way in every viewer)."""
    q = q.copy()
    for f in range(1, len(q)):
        flip = np.einsum("jk,jk->j", q[f], q[f - 1]) < 0
        q[f, flip] *= -1
    return q


def _rotation_matrices(q: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(np.asarray(q, float).reshape(-1, 4)).as_matrix()


def write_glb(path, built, rec, *, mode: str = "skin", normals: bool = True) -> Path:
    """Animated glTF binary of every skinned body (see the module doc): ``mode`` "skin" (a glTF
    skin driven by one joint per particle) or "morph" (one morph target per frame).

    A body whose skin would need more than 65,535 joints (the format's limit) is written with
    morph targets; the file's ``extras.modes`` says which mode each body got.
    """
    if mode not in GLTF_MODES:
        raise ValueError(f"mode: expected one of {', '.join(GLTF_MODES)}, got {mode!r}")
    times = np.asarray(rec["times"], float)
    times = (times - times[0]).astype(np.float32)
    nf = len(times)
    g = _Glb()
    t_acc = g.add(times, minmax=True) if nf > 1 else None
    gltf_nodes, meshes, materials, skins, samplers, channels = [], [], [], [], [], []
    scene_nodes, modes, trunc = [], {}, 0.0
    colors = built.colors()
    w_acc = None
    for k, (skin, frames) in enumerate(zip(built.skins, rec["vertices"])):
        if skin is None:
            continue
        name = built.scene.bodies[k].name
        c = colors[k]
        materials.append(
            {
                "name": name,
                "pbrMetallicRoughness": {
                    "baseColorFactor": [float(c[0]), float(c[1]), float(c[2]), 1.0],
                    "metallicFactor": 0.0,
                    "roughnessFactor": 0.45,
                },
                "doubleSided": False,
            }
        )
        faces = np.asarray(skin.faces)
        nv = skin.num_vertices
        idx = faces.astype(np.uint16 if nv <= 65535 else np.uint32).reshape(-1)
        prim = {"mode": 4, "material": len(materials) - 1}
        body_mode = mode
        if mode == "skin":
            joints, weights, used, tr = skin_influences(skin.indices, skin.weights)
            if len(used) > _MAX_JOINTS:
                body_mode = "morph"
        modes[name] = body_mode
        if body_mode == "skin":
            trunc = max(trunc, tr)
            rest = z_up_to_y_up(np.asarray(skin.rest_vertices, float))
            prim["attributes"] = {
                "POSITION": g.add(rest.astype(np.float32), target=_ARRAY, minmax=True)
            }
            if normals:
                n0 = vertex_normals(rest, faces).astype(np.float32)
                prim["attributes"]["NORMAL"] = g.add(n0, target=_ARRAY)
            prim["attributes"]["JOINTS_0"] = g.add(joints, target=_ARRAY)
            prim["attributes"]["WEIGHTS_0"] = g.add(weights, target=_ARRAY)
            prim["indices"] = g.add(idx, target=_ELEMENTS)
            # joints: particle frames T(x) R, in glTF's axes
            sl = slice(skin.start, skin.start + skin.count)
            xr = z_up_to_y_up(np.asarray(built.world.rest_positions[sl][used], float))
            qr = _quat_y_up(built.world.rest_orientations[sl][used])
            X = z_up_to_y_up(np.asarray(rec["positions"][:, sl][:, used], float))
            Q = _continuous(_quat_y_up(rec["orientations"][:, sl][:, used]))
            J = len(used)
            Rr = _rotation_matrices(qr)  # (J, 3, 3)
            ibm = np.zeros((J, 4, 4))
            ibm[:, :3, :3] = Rr.transpose(0, 2, 1)
            ibm[:, :3, 3] = -np.einsum("jba,jb->ja", Rr, xr)
            ibm[:, 3, 3] = 1.0
            # column-major, as glTF stores matrices
            ibm_acc = g.add(ibm.transpose(0, 2, 1).reshape(J, 16).astype(np.float32))
            first = len(gltf_nodes)
            for j in range(J):
                gltf_nodes.append(
                    {
                        "name": f"{name}/p{int(used[j])}",
                        "translation": _floats(X[0, j]),
                        "rotation": _floats(Q[0, j]),
                    }
                )
            joint_nodes = list(range(first, first + J))
            gltf_nodes.append({"name": f"{name} skeleton", "children": joint_nodes})
            root = len(gltf_nodes) - 1
            skins.append(
                {
                    "name": name,
                    "inverseBindMatrices": ibm_acc,
                    "joints": joint_nodes,
                    "skeleton": root,
                }
            )
            meshes.append({"name": name, "primitives": [prim]})
            gltf_nodes.append({"name": name, "mesh": len(meshes) - 1, "skin": len(skins) - 1})
            scene_nodes += [root, len(gltf_nodes) - 1]
            if nf > 1:
                tv = g.view(X.transpose(1, 0, 2).astype(np.float32))  # (J, F, 3)
                rv = g.view(Q.transpose(1, 0, 2).astype(np.float32))  # (J, F, 4)
                for j in range(J):
                    for path_, view, nc in (("translation", tv, 3), ("rotation", rv, 4)):
                        out = g.accessor(view, np.float32, nf, nc, offset=4 * nc * nf * j)
                        samplers.append({"input": t_acc, "output": out, "interpolation": "LINEAR"})
                        channels.append(
                            {
                                "sampler": len(samplers) - 1,
                                "target": {"node": first + j, "path": path_},
                            }
                        )
            continue
        # morph targets: frame 0 is the mesh, frame f a target
        V = z_up_to_y_up(np.asarray(frames, float))  # (F, V, 3)
        base = V[0].astype(np.float32)
        prim["attributes"] = {"POSITION": g.add(base, target=_ARRAY, minmax=True)}
        n0 = None
        if normals:
            n0 = vertex_normals(V[0], faces).astype(np.float32)
            prim["attributes"]["NORMAL"] = g.add(n0, target=_ARRAY)
        prim["indices"] = g.add(idx, target=_ELEMENTS)
        targets = []
        for f in range(nf):
            d = (V[f] - V[0]).astype(np.float32)
            t = {"POSITION": g.add(d, target=_ARRAY, minmax=True)}
            if normals:
                nf_ = vertex_normals(V[f], faces).astype(np.float32)
                t["NORMAL"] = g.add(nf_ - n0, target=_ARRAY)
            targets.append(t)
        prim["targets"] = targets
        meshes.append(
            {
                "name": name,
                "primitives": [prim],
                "weights": [1.0 if f == 0 else 0.0 for f in range(nf)],
                "extras": {"targetNames": [f"frame{f:04d}" for f in range(nf)]},
            }
        )
        gltf_nodes.append({"name": name, "mesh": len(meshes) - 1})
        scene_nodes.append(len(gltf_nodes) - 1)
        if nf > 1:
            if w_acc is None:
                w_acc = g.add(np.eye(nf, dtype=np.float32).reshape(-1))
            samplers.append({"input": t_acc, "output": w_acc, "interpolation": "LINEAR"})
            channels.append(
                {
                    "sampler": len(samplers) - 1,
                    "target": {"node": len(gltf_nodes) - 1, "path": "weights"},
                }
            )
    if not meshes:
        raise ValueError("glb: no body has a skinned mesh to export (skin = false everywhere)")
    gltf = {
        "asset": {"generator": "opsim", "version": "2.0"},
        "scene": 0,
        "scenes": [{"name": built.scene.name, "nodes": scene_nodes}],
        "nodes": gltf_nodes,
        "meshes": meshes,
        "materials": materials,
        "extras": {
            "frames": nf,
            "fps": built.scene.output.fps,
            "up": "y (opsim's z-up (x, y, z) written as (x, z, -y))",
            "modes": modes,
            "skin_weight_truncation": trunc,
        },
    }
    if skins:
        gltf["skins"] = skins
    if channels:
        gltf["animations"] = [
            {"name": built.scene.name, "samplers": samplers, "channels": channels}
        ]
    return g.save(path, gltf)


def _sequence_parts(built, rec, f: int):
    colors = built.colors()
    for k, (skin, frames) in enumerate(zip(built.skins, rec["vertices"])):
        if skin is not None:
            yield built.scene.bodies[k].name, frames[f], np.asarray(skin.faces), colors[k]


def write_mesh_sequence(folder, built, rec, fmt: str = "ply") -> list:
    """One file per frame with every skinned body, z-up, in metres: ``frame_NNNN.ply`` (binary,
    vertex colours per body) or ``frame_NNNN.obj`` (one ``o`` object per body)."""
    if fmt not in MESH_SEQUENCE_FORMATS:
        raise ValueError(
            f"mesh sequence: expected one of {', '.join(MESH_SEQUENCE_FORMATS)}, got {fmt!r}"
        )
    if fmt == "ply":
        return write_ply_frames(folder, built, rec)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for f in range(len(rec["times"])):
        lines, offset = [f"# opsim {built.scene.name}: frame {f}, t = {rec['times'][f]:.6g} s\n"], 1
        parts = list(_sequence_parts(built, rec, f))
        if not parts:
            break
        for name, v, faces, _ in parts:
            lines.append(f"o {_obj_name(name)}\n")
            lines.append("".join(f"v {x:.7g} {y:.7g} {z:.7g}\n" for x, y, z in v.tolist()))
            lines.append("".join(f"f {a} {b} {c}\n" for a, b, c in (faces + offset).tolist()))
            offset += len(v)
        p = folder / f"frame_{f:04d}.obj"
        p.write_text("".join(lines), encoding="utf-8")
        out.append(p)
    return out


def _obj_name(name: str) -> str:
    return "_".join(name.split()) or "body"


def write_usd(path, built, rec) -> Path:
    """USD stage (``.usdc``/``.usda`` by the suffix, needs ``usd-core``: ``pip install
    opsim[usd]``): one Mesh per skinned body with time-sampled points, z-up, metres, time
    codes = frames at ``output.fps``."""
    try:
        from pxr import Gf, Sdf, Usd, UsdGeom, Vt
    except ImportError:
        raise ValueError(
            "usd: needs the usd-core package (pip install usd-core, or opsim[usd])"
        ) from None
    fps = float(built.scene.output.fps)
    nf = len(rec["times"])
    stage = Usd.Stage.CreateNew(os.fspath(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(fps)
    stage.SetFramesPerSecond(fps)
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(max(nf - 1, 0))
    root = UsdGeom.Xform.Define(stage, "/opsim")
    stage.SetDefaultPrim(root.GetPrim())
    colors = built.colors()
    for k, (skin, frames) in enumerate(zip(built.skins, rec["vertices"])):
        if skin is None:
            continue
        nm = "".join(ch if ch.isalnum() else "_" for ch in built.scene.bodies[k].name)
        if not nm or nm[0].isdigit():
            nm = f"body_{nm}"
        mesh = UsdGeom.Mesh.Define(stage, Sdf.Path(f"/opsim/{nm}"))
        faces = np.asarray(skin.faces)
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(faces)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray(faces.reshape(-1).tolist()))
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, colors[k]))]))
        pts = mesh.CreatePointsAttr()
        ext = mesh.CreateExtentAttr()
        for f in range(nf):
            v = np.asarray(frames[f], np.float32)
            pts.Set(Vt.Vec3fArray.FromNumpy(v), Usd.TimeCode(f))
            ext.Set(
                Vt.Vec3fArray([Gf.Vec3f(*map(float, v.min(0))), Gf.Vec3f(*map(float, v.max(0)))]),
                Usd.TimeCode(f),
            )
    stage.GetRootLayer().Save()
    return Path(path)


def write_ply_frames(folder, built, rec) -> list:
    """One binary PLY per frame with every skinned body (vertex colours per body)."""
    import trimesh

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    colors = built.colors()
    out = []
    for f in range(len(rec["times"])):
        parts = []
        for k, (skin, frames) in enumerate(zip(built.skins, rec["vertices"])):
            if skin is None:
                continue
            m = trimesh.Trimesh(frames[f], skin.faces, process=False)
            m.visual.vertex_colors = np.tile(
                (np.array(colors[k]) * 255).astype(np.uint8), (len(frames[f]), 1)
            )
            parts.append(m)
        if not parts:
            break
        m = trimesh.util.concatenate(parts) if len(parts) > 1 else parts[0]
        p = folder / f"frame_{f:04d}.ply"
        m.export(p)
        out.append(p)
    return out


def _drawables(built, rec):
    from .preview import Drawable, particle_mesh

    out = []
    colors = built.colors()
    moving = np.zeros(built.world.num_particles, bool)  # kinematic pins: no pedestal
    for m in getattr(built.world, "pin_motions", []):
        moving[m["particles"]] = True
    for k, (h, skin, frames) in enumerate(zip(built.handles, built.skins, rec["vertices"])):
        body = h.body
        pb = _pedestals(body, moving[h.slice])
        if skin is not None:
            out.append(Drawable(frames, skin.faces, colors[k], pb, body.name))
        else:
            sl = h.slice
            v, f = particle_mesh(
                rec["positions"][:, sl], rec["orientations"][:, sl], built.world.radii[sl]
            )
            out.append(Drawable(v, f, colors[k], pb, body.name))
    from .preview import collider_drawables

    return out + collider_drawables(built, rec["times"])


def _pedestals(body, skip=None) -> list:
    """Boxes around the connected clusters of a body's pinned particles (except ``skip``)."""
    pinned = body.pinned if skip is None else body.pinned & ~skip
    if not pinned.any():
        return []
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    x = body.positions[pinned]
    h = body.spacing or float(np.min(body.radii)) * 2
    pairs = cKDTree(x).query_pairs(1.8 * h, output_type="ndarray")
    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(x), len(x)))
    k, lab = connected_components(g, directed=False)
    pad = 0.8 * h
    return [(x[lab == c].min(0) - pad, x[lab == c].max(0) + pad) for c in range(k)]


def _other_planes(built):
    """Planes other than horizontal upward ones, as (normal, offset)."""
    return [
        (n, off)
        for n, off, _ in built.world.planes
        if not (abs(n[0]) < 1e-9 and abs(n[1]) < 1e-9 and n[2] > 0)
    ]


def _ground(built):
    """Height of the lowest horizontal upward plane, or None."""
    hs = [
        off / n[2]
        for n, off, _ in built.world.planes
        if abs(n[0]) < 1e-9 and abs(n[1]) < 1e-9 and n[2] > 0
    ]
    return min(hs) if hs else None


def write_previews(folder, built, rec, *, max_frames: int = 30, progress: bool = False) -> list:
    """``preview.png`` (a strip of ``output.strip_frames`` frames, 2 × 2 supersampled) and,
    if asked, ``preview.gif`` (at most ``max_frames`` frames at ``output.gif_fps``, one
    sample per pixel: the GIF's 192 colours hide the difference). ``progress`` shows a
    progress bar on stderr."""
    import sys

    from tqdm import tqdm

    from .preview import Renderer, compose_gif, compose_strip, gif_frames, strip_frames

    o = built.scene.output
    times = rec["times"]
    ds = _drawables(built, rec)
    kw = dict(
        ground=_ground(built),
        planes=_other_planes(built),
        size=o.size,
        elev=o.elevation,
        azim=o.azimuth,
    )
    sf = strip_frames(len(times), o.strip_frames)
    gf = gif_frames(times, o.gif_fps, max_frames) if o.gif else np.zeros(0, int)
    jobs = [("strip", int(f)) for f in sf] + [("gif", int(f)) for f in gf]
    renderers = {"strip": Renderer(ds, supersample=2, **kw)}
    if len(gf):
        renderers["gif"] = Renderer(ds, supersample=1, **kw)
    bar = tqdm(
        total=len(jobs),
        unit="frame",
        desc="preview",
        disable=not progress,
        leave=False,
        file=sys.stderr,
    )

    images = []
    try:
        for kind, f in jobs:
            images.append(renderers[kind].render(f, f"t = {times[f]:.2f} s"))
            bar.update(1)
    finally:
        bar.close()
    folder = Path(folder)
    files = [compose_strip(folder / "preview.png", images[: len(sf)], _title(built))]
    if o.gif:
        files.append(compose_gif(folder / "preview.gif", images[len(sf) :], times, gf))
    return files


def _title(built) -> str:
    sc = built.scene
    n = built.world.num_particles
    return f"opsim · {sc.name} — {n} particles, {built.world.num_groups} groups, dt = {sc.dt:.4g} s, {sc.iterations} iterations"


def _lowest_ellipsoid(X: np.ndarray, Q: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """(F, N) z of each ellipsoid's lowest point: z − sqrt((R D Rᵀ)_zz)."""
    from scipy.spatial.transform import Rotation

    F, N = X.shape[:2]
    R = Rotation.from_quat(Q.reshape(-1, 4)).as_matrix().reshape(F, N, 3, 3)
    ext = np.sqrt(np.einsum("fnk,nk->fn", R[:, :, 2, :] ** 2, radii**2))
    return X[..., 2] - ext


def summary(built, rec, duration: float) -> dict:
    """The run's summary (what ``summary.json`` holds)."""
    sc, w = built.scene, built.world
    X, Q = rec["positions"], rec["orientations"]
    finite = bool(rec["finite"])
    bodies = []
    low = {"z": None}
    radii = w.radii
    for k, h in enumerate(built.handles):
        sl = h.slice
        body = h.body
        entry = {
            "name": body.name,
            "particles": h.count,
            "groups": h.group_count,
            "mass_kg": _r(body.mass),
            "pinned": int(body.pinned.sum()),
            "spacing_m": body.spacing,
        }
        if finite:
            ez = _lowest_ellipsoid(X[:, sl], Q[:, sl], radii[sl])
            f, i = np.unravel_index(np.argmin(ez), ez.shape)
            m = body.masses[:, None]
            com = (m[None] * X[:, sl]).sum(1) / m.sum()
            disp = np.linalg.norm(X[:, sl] - X[0, sl][None], axis=2)
            entry.update(
                lowest_point_m=_r(ez[f, i]),
                lowest_particle_center_m=_r(X[:, sl, 2].min()),
                center_of_mass_start_m=[_r(c) for c in com[0]],
                center_of_mass_end_m=[_r(c) for c in com[-1]],
                max_displacement_m=_r(disp.max()),
                final_max_displacement_m=_r(disp[-1].max()),
                final_speed_max_m_s=round(
                    float(np.linalg.norm(rec["velocities"][-1, sl], axis=1).max()), 6
                ),
            )
            skin = built.skins[k]
            if skin is not None:
                vz = rec["vertices"][k][..., 2]
                entry.update(
                    mesh_vertices=int(skin.num_vertices),
                    mesh_faces=int(len(skin.faces)),
                    lowest_mesh_vertex_m=_r(vz.min()),
                )
            if low["z"] is None or ez[f, i] < low["z"]:
                low = {
                    "z": _r(ez[f, i]),
                    "body": body.name,
                    "frame": int(f),
                    "time_s": _r(rec["times"][f]),
                    "particle": int(i),
                    "what": "lowest point of a particle ellipsoid",
                }
        bodies.append(entry)
    nf = len(rec["times"])
    return {
        "scene": sc.name,
        "source": sc.source,
        "description": sc.description,
        "frames": nf,
        "fps": sc.output.fps,
        "dt": sc.dt,
        "iterations": sc.iterations,
        "steps": int(rec["steps"]),
        "duration_s": _r(rec["times"][-1] - rec["times"][0]),
        "particles": w.num_particles,
        "groups": w.num_groups,
        "memberships": w.num_memberships,
        "bodies": bodies,
        "finite": finite,
        "lowest_point": low,
        "steps_per_second": round(rec["steps"] / max(rec["wall_time_s"], 1e-9), 2),
    }


def _r(x) -> float:
    """Rounded to 1e-6 (and -0.0 printed as 0.0)."""
    return round(float(x), 6) + 0.0


def finite_json(data):
    """``data`` with every non-finite float (NaN, ±inf) replaced by None (JSON null), numpy
    scalars and arrays made plain: what strict JSON can hold."""
    if isinstance(data, dict):
        return {str(k): finite_json(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [finite_json(v) for v in data]
    if isinstance(data, np.ndarray):
        return finite_json(data.tolist())
    if isinstance(data, (bool, np.bool_)):
        return bool(data)
    if isinstance(data, (int, np.integer)):
        return int(data)
    if isinstance(data, (float, np.floating)):
        x = float(data)
        return x if math.isfinite(x) else None
    return data


def write_json(path, data) -> Path:
    """Strict JSON (no NaN or Infinity: non-finite numbers are written as null)."""
    text = json.dumps(finite_json(data), indent=2, allow_nan=False)
    Path(path).write_text(text + "\n", encoding="utf-8")
    return Path(path)
