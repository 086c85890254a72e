"""Surface meshes: loading (trimesh for surfaces, meshio for volume meshes) and the checks a
mesh must pass before it can be filled with particles.

A solid is a closed, consistently wound triangle surface enclosing a positive volume. Every
problem is a :class:`ValueError` (or :class:`FileNotFoundError`) naming the file and the
problem; :func:`check_solid` can repair small holes and flipped faces on request
(``repair=True``, ``opsim run --repair``) with :mod:`trimesh.repair`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import trimesh

__all__ = [
    "SURFACE_FORMATS",
    "UP_AXES",
    "as_mesh",
    "check_solid",
    "default_up",
    "load_mesh",
    "mesh_from_volume",
]

#: File extensions read by trimesh as surface meshes; every other extension goes to meshio.
SURFACE_FORMATS = (".obj", ".stl", ".ply", ".off", ".glb", ".gltf")
#: Formats that are y-up by their specification (glTF); every other file is read as z-up.
Y_UP_FORMATS = (".glb", ".gltf")
#: The up axes a mesh file may declare (``up = "y"`` on a scene body).
UP_AXES = ("z", "y")
# y-up → opsim's z-up, (x, y, z) ↦ (x, −z, y): a rotation of +90° about x, the inverse of the
# (x, y, z) ↦ (x, z, −y) that opsim.export applies when it writes glTF
_Y_UP_TO_Z_UP = np.array(
    [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


def _ext(p: Path) -> str:
    return "".join(p.suffixes[-2:]).lower() if p.name.lower().endswith(".gz") else p.suffix.lower()


def default_up(path) -> str:
    """The up axis a mesh file is read with by default: "y" for glTF (its specification),
    "z" (opsim's own convention) for everything else."""
    return "y" if _ext(Path(os.fspath(path))) in Y_UP_FORMATS else "z"


# Outward faces of a positively oriented tetrahedron (det[p1-p0, p2-p0, p3-p0] > 0) and of a
# hexahedron in VTK order (bottom 0-1-2-3 counter-clockwise seen from above, top 4-5-6-7).
_TET_FACES = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
_HEX_QUADS = np.array(
    [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
)


def load_mesh(path, *, repair: bool = False, up: str | None = None) -> trimesh.Trimesh:
    """Read a closed surface (OBJ, STL, PLY, OFF, glTF/GLB) or the boundary of a volume mesh
    (any format meshio reads: .msh, .vtk, .vtu, .mesh, .inp, ...) and check that it is a solid.

    ``up``: the file's up axis, "z" or "y"; by default "y" for glTF (its specification) and
    "z" for everything else (:func:`default_up`). A y-up mesh is turned into opsim's z-up
    frame by (x, y, z) ↦ (x, −z, y), the inverse of what glTF export writes.

    Raises FileNotFoundError for a missing file and ValueError naming the file for anything
    that is not a solid (see :func:`check_solid`).
    """
    p = Path(os.fspath(path))
    if up is not None and up not in UP_AXES:
        raise ValueError(f"up: expected one of {', '.join(UP_AXES)}, got {up!r}")
    if not p.is_file():
        raise FileNotFoundError(f"{p}: mesh file not found")
    ext = _ext(p)
    try:
        if ext in SURFACE_FORMATS:
            mesh = trimesh.load(str(p), force="mesh", process=True)
        else:
            mesh = mesh_from_volume(_read_meshio(p))
    except (ValueError, FileNotFoundError):
        raise
    except Exception as exc:  # parsers raise anything: report it as unreadable
        raise ValueError(f"{p}: cannot read mesh ({type(exc).__name__}: {exc})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{p}: contains no triangles")
    if (up or default_up(p)) == "y":
        mesh.apply_transform(_Y_UP_TO_Z_UP)
    return check_solid(mesh, name=str(p), repair=repair)


def _read_meshio(p: Path):
    import meshio

    try:
        return meshio.read(str(p))
    except meshio.ReadError as exc:
        raise ValueError(f"{p}: cannot read mesh ({exc})") from None


def mesh_from_volume(m) -> trimesh.Trimesh:
    """Boundary surface of a meshio mesh: faces of tetrahedra and hexahedra used by one cell
    only, oriented outward; triangle and quad cells are taken as the surface when the mesh has
    no volume cells."""
    pts = np.asarray(m.points, float)
    if pts.shape[1] == 2:
        raise ValueError("a 2-D mesh has no volume")
    faces = []
    for block in m.cells:
        c = np.asarray(block.data)
        if block.type in ("tetra", "tetra10"):
            c = c[:, :4]
            d = pts[c[:, 1:]] - pts[c[:, :1]]
            c = np.where((np.linalg.det(d) < 0)[:, None], c[:, [0, 2, 1, 3]], c)
            faces.append(c[:, _TET_FACES].reshape(-1, 3))
        elif block.type in ("hexahedron", "hexahedron20", "hexahedron27"):
            c = c[:, :8]
            # orientation from the corner-0 Jacobian; mirror the element if it is negative
            d = pts[c[:, [1, 3, 4]]] - pts[c[:, :1]]
            c = np.where((np.linalg.det(d) < 0)[:, None], c[:, [0, 3, 2, 1, 4, 7, 6, 5]], c)
            q = c[:, _HEX_QUADS].reshape(-1, 4)
            faces.append(np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]]))
    if faces:
        f = np.concatenate(faces)
        # keep faces appearing once (interior faces appear twice, with opposite windings);
        # hex quads are split along the same diagonal on both sides of a shared face
        key = np.sort(f, axis=1)
        _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        f = f[cnt[inv.ravel()] == 1]
    else:
        surf = [np.asarray(b.data) for b in m.cells if b.type == "triangle"]
        surf += [
            np.asarray(b.data)[:, [0, 1, 2, 0, 2, 3]].reshape(-1, 3)
            for b in m.cells
            if b.type == "quad"
        ]
        if not surf:
            raise ValueError("has no tetrahedra, hexahedra, triangles or quads")
        f = np.concatenate(surf)
    return trimesh.Trimesh(pts, f, process=True)


def as_mesh(mesh_or_path, *, repair: bool = False, name: str | None = None) -> trimesh.Trimesh:
    """A checked solid from a path, a :class:`trimesh.Trimesh` or a ``(vertices, faces)`` pair.
    The input is not modified."""
    if isinstance(mesh_or_path, (str, os.PathLike)):
        return load_mesh(mesh_or_path, repair=repair)
    if isinstance(mesh_or_path, trimesh.Trimesh):
        mesh = mesh_or_path.copy()
    elif isinstance(mesh_or_path, (tuple, list)) and len(mesh_or_path) == 2:
        v, f = mesh_or_path
        mesh = trimesh.Trimesh(np.asarray(v, float), np.asarray(f, int), process=True)
    else:
        raise ValueError(
            f"mesh: expected a path, a trimesh.Trimesh or (vertices, faces), "
            f"got {type(mesh_or_path).__name__}"
        )
    return check_solid(mesh, name=name or "mesh", repair=repair)


def check_solid(
    mesh: trimesh.Trimesh, *, name: str = "mesh", repair: bool = False
) -> trimesh.Trimesh:
    """Check (and with ``repair`` mend) that ``mesh`` is a closed solid; returns it.

    Checks, in order: finite vertices; at least one face; watertight (every edge shared by
    two faces) and consistently wound; non-zero enclosed volume. An inside-out mesh (negative
    volume) is turned right side out. With ``repair``, holes are filled
    (:func:`trimesh.repair.fill_holes`), windings and normals made consistent and duplicate and
    degenerate faces removed before the checks.
    """
    if not np.all(np.isfinite(mesh.vertices)):
        raise ValueError(f"{name}: vertices contain NaN or inf")
    if len(mesh.faces) == 0:
        raise ValueError(f"{name}: contains no triangles")
    if repair:
        mesh.merge_vertices()
        mesh.update_faces(mesh.nondegenerate_faces())
        mesh.update_faces(mesh.unique_faces())
        mesh.remove_unreferenced_vertices()
        trimesh.repair.fix_winding(mesh)
        trimesh.repair.fill_holes(mesh)
        trimesh.repair.fix_normals(mesh)
    ext = mesh.extents
    if np.min(ext) <= 1e-12 * max(float(np.max(ext)), 1e-300):
        raise ValueError(
            f"{name}: encloses zero volume (it is flat: extents {np.round(ext, 6).tolist()})"
        )
    if not mesh.is_watertight:
        edges = mesh.edges_sorted
        _, counts = np.unique(edges, axis=0, return_counts=True)
        open_edges = int(np.sum(counts == 1))
        bad = int(np.sum(counts > 2))
        what = f"{open_edges} open edges" + (
            f", {bad} edges shared by more than two faces" if bad else ""
        )
        hint = (
            "automatic repair (fill_holes) did not close it; close it in a mesh editor"
            if repair
            else "pass repair=True (opsim run --repair) to try filling the holes"
        )
        raise ValueError(f"{name}: mesh is not watertight ({what}); {hint}")
    if not mesh.is_winding_consistent:
        hint = "" if repair else "; pass repair=True (opsim run --repair) to fix the windings"
        raise ValueError(f"{name}: faces are not consistently wound{hint}")
    vol = float(mesh.volume)
    if abs(vol) <= 1e-9 * float(np.prod(ext)):
        raise ValueError(f"{name}: encloses zero volume (volume {vol:.3g})")
    if vol < 0:
        mesh.invert()
    return mesh
