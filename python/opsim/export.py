"""Writing a simulation out: an animated glTF of the skinned meshes, per-frame PLY, particle
states (.npz), ``summary.json`` and the previews.

glTF (``.glb``)
---------------
One mesh node per skinned body. Frame 0 is the mesh itself; every frame f is a morph target
(position and normal differences from frame 0), and one animation drives the morph weights
(weight vector e_f at time t_f, linear in between), so any glTF 2.0 viewer plays it back.
glTF is y-up: a point (x, y, z) of opsim (z up) is written as (x, z, −y).

``particles.npz``
-----------------
``times`` (F,), ``positions`` (F, N, 3), ``orientations`` (F, N, 4) (x, y, z, w),
``velocities`` (F, N, 3), and per particle ``rest_positions``, ``masses``, ``radii``,
``pinned``; per body ``body_names``, ``body_start``, ``body_count``; per frame arrays float32,
the others float64.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

__all__ = [
    "summary",
    "vertex_normals",
    "write_glb",
    "write_json",
    "write_npz",
    "write_ply_frames",
    "write_previews",
    "z_up_to_y_up",
]


def z_up_to_y_up(v: np.ndarray) -> np.ndarray:
    """(…, 3) z-up coordinates → glTF's y-up: (x, y, z) ↦ (x, z, −y)."""
    v = np.asarray(v)
    return np.stack([v[..., 0], v[..., 2], -v[..., 1]], axis=-1)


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


def write_glb(path, built, rec, *, normals: bool = True) -> Path:
    """Animated glTF binary of every skinned body (see the module doc)."""
    import pygltflib as G

    times = rec["times"].astype(np.float32)
    t0 = float(times[0])
    times = times - t0
    nf = len(times)
    blob = bytearray()
    views, accessors = [], []

    def add(arr: np.ndarray, acc_type: str, comp: int, *, target=None, minmax=False) -> int:
        arr = np.ascontiguousarray(arr)
        while len(blob) % 4:
            blob.append(0)
        off = len(blob)
        blob.extend(arr.tobytes())
        views.append(G.BufferView(buffer=0, byteOffset=off, byteLength=arr.nbytes, target=target))
        a = G.Accessor(
            bufferView=len(views) - 1,
            componentType=comp,
            count=int(arr.shape[0]),
            type=acc_type,
        )
        if minmax:
            flat = arr.reshape(arr.shape[0], -1)
            a.min = [float(x) for x in flat.min(0)]
            a.max = [float(x) for x in flat.max(0)]
        accessors.append(a)
        return len(accessors) - 1

    t_acc = add(times, G.SCALAR, G.FLOAT, minmax=True)
    weights = np.eye(nf, dtype=np.float32).reshape(-1)
    w_acc = add(weights, G.SCALAR, G.FLOAT)
    meshes, nodes, materials, channels, samplers = [], [], [], [], []
    colors = built.colors()
    for k, (skin, frames) in enumerate(zip(built.skins, rec["vertices"])):
        if skin is None:
            continue
        faces = skin.faces.astype(np.uint32)
        V = z_up_to_y_up(frames).astype(np.float32)  # (F, V, 3)
        base = V[0]
        attrs = G.Attributes(
            POSITION=add(base, G.VEC3, G.FLOAT, target=G.ARRAY_BUFFER, minmax=True)
        )
        n0 = None
        if normals:
            n0 = vertex_normals(base.astype(np.float64), faces.astype(np.int64)).astype(np.float32)
            attrs.NORMAL = add(n0, G.VEC3, G.FLOAT, target=G.ARRAY_BUFFER)
        idx = add(faces.reshape(-1), G.SCALAR, G.UNSIGNED_INT, target=G.ELEMENT_ARRAY_BUFFER)
        targets = []
        for f in range(nf):
            t = {"POSITION": add(V[f] - base, G.VEC3, G.FLOAT, target=G.ARRAY_BUFFER, minmax=True)}
            if normals:
                nf_ = vertex_normals(V[f].astype(np.float64), faces.astype(np.int64)).astype(
                    np.float32
                )
                t["NORMAL"] = add(nf_ - n0, G.VEC3, G.FLOAT, target=G.ARRAY_BUFFER)
            targets.append(t)
        c = colors[k]
        materials.append(
            G.Material(
                name=built.scene.bodies[k].name,
                pbrMetallicRoughness=G.PbrMetallicRoughness(
                    baseColorFactor=[float(c[0]), float(c[1]), float(c[2]), 1.0],
                    metallicFactor=0.0,
                    roughnessFactor=0.45,
                ),
                doubleSided=False,
            )
        )
        meshes.append(
            G.Mesh(
                name=built.scene.bodies[k].name,
                primitives=[
                    G.Primitive(
                        attributes=attrs,
                        indices=idx,
                        material=len(materials) - 1,
                        targets=targets,
                        mode=G.TRIANGLES,
                    )
                ],
                weights=[1.0 if f == 0 else 0.0 for f in range(nf)],
                extras={"targetNames": [f"frame{f:04d}" for f in range(nf)]},
            )
        )
        nodes.append(G.Node(name=built.scene.bodies[k].name, mesh=len(meshes) - 1))
        samplers.append(G.AnimationSampler(input=t_acc, output=w_acc, interpolation="LINEAR"))
        channels.append(
            G.AnimationChannel(
                sampler=len(samplers) - 1,
                target=G.AnimationChannelTarget(node=len(nodes) - 1, path="weights"),
            )
        )
    if not meshes:
        raise ValueError("glb: no body has a skinned mesh to export (skin = false everywhere)")
    gltf = G.GLTF2(
        asset=G.Asset(generator="opsim", version="2.0"),
        scene=0,
        scenes=[G.Scene(name=built.scene.name, nodes=list(range(len(nodes))))],
        nodes=nodes,
        meshes=meshes,
        materials=materials,
        accessors=accessors,
        bufferViews=views,
        buffers=[G.Buffer(byteLength=len(blob))],
        animations=[G.Animation(name=built.scene.name, samplers=samplers, channels=channels)]
        if nf > 1
        else [],
        extras={
            "frames": nf,
            "fps": built.scene.output.fps,
            "up": "y (converted from opsim's z-up)",
        },
    )
    gltf.set_binary_blob(bytes(blob))
    gltf.save_binary(os.fspath(path))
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
    for k, (h, skin, frames) in enumerate(zip(built.handles, built.skins, rec["vertices"])):
        body = h.body
        pb = _pedestals(body)
        if skin is not None:
            out.append(Drawable(frames, skin.faces, colors[k], pb, body.name))
        else:
            sl = h.slice
            v, f = particle_mesh(
                rec["positions"][:, sl], rec["orientations"][:, sl], built.world.radii[sl]
            )
            out.append(Drawable(v, f, colors[k], pb, body.name))
    return out


def _pedestals(body) -> list:
    """Boxes around the connected clusters of a body's pinned particles."""
    if not body.pinned.any():
        return []
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    x = body.positions[body.pinned]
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


def write_previews(folder, built, rec) -> list:
    """``preview.png`` (a strip of frames) and, if asked, ``preview.gif``."""
    from .preview import write_gif, write_strip

    o = built.scene.output
    ds = _drawables(built, rec)
    kw = dict(
        ground=_ground(built),
        planes=_other_planes(built),
        size=o.size,
        elev=o.elevation,
        azim=o.azimuth,
    )
    folder = Path(folder)
    files = [
        write_strip(
            folder / "preview.png",
            ds,
            rec["times"],
            count=o.strip_frames,
            title=_title(built),
            **kw,
        )
    ]
    if o.gif:
        files.append(write_gif(folder / "preview.gif", ds, rec["times"], fps=o.gif_fps, **kw))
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


def write_json(path, data) -> Path:
    Path(path).write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    return Path(path)
