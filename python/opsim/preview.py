"""Offscreen previews of a simulation: a PNG strip of frames and an animated GIF.

Rendered with matplotlib (Agg, no display needed): each triangle of the skinned meshes is
shaded by a Blinn–Phong model under one directional key light plus a fill light, over a
checkered ground with soft drop shadows (the meshes projected along the light onto the ground)
and a pedestal where a body is pinned. The camera frames every body over the whole animation,
so nothing leaves the picture. Pillow writes the GIF.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["Drawable", "render_frames", "write_gif", "write_strip"]

_KEY = np.array([-0.45, -0.75, 0.85])
_KEY = _KEY / np.linalg.norm(_KEY)
_FILL = np.array([0.8, 0.3, 0.35])
_FILL = _FILL / np.linalg.norm(_FILL)
# shadows fall along a steeper light than the key, so they stay under the bodies
_SUN = np.array([-0.2, -0.3, 1.0])
_SUN = _SUN / np.linalg.norm(_SUN)
_BG = (0.97, 0.97, 0.98)

#: Default colours of bodies, in the order they appear in a scene.
PALETTE = [
    (0.93, 0.33, 0.25),  # jelly red
    (0.25, 0.55, 0.86),  # blue
    (0.98, 0.76, 0.18),  # duck yellow
    (0.35, 0.74, 0.42),  # green
    (0.66, 0.45, 0.82),  # violet
    (0.95, 0.55, 0.15),  # orange
]


@dataclass
class Drawable:
    """One body as drawn: its faces and per-frame vertices (F, V, 3), colour, and the boxes
    (lo, hi) around its clusters of pinned particles (drawn as pedestals from the ground)."""

    vertices: np.ndarray
    faces: np.ndarray
    color: tuple = (0.8, 0.3, 0.3)
    pedestals: list = field(default_factory=list)
    name: str = ""
    extra: dict = field(default_factory=dict)


def _shade(tri: np.ndarray, color, cam_dir) -> np.ndarray:
    """RGBA per triangle (T, 3, 3) -> (T, 4)."""
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    key = np.clip(n @ _KEY, 0, None)
    fill = np.clip(n @ _FILL, 0, None)
    h = _KEY + cam_dir
    h = h / np.linalg.norm(h)
    spec = np.clip(n @ h, 0, None) ** 40
    rim = np.clip(1 - np.abs(n @ cam_dir), 0, 1) ** 3
    c = np.asarray(color, float)
    rgb = (
        c * (0.28 + 0.68 * key[:, None] + 0.22 * fill[:, None])
        + 0.35 * spec[:, None]
        + 0.12 * rim[:, None]
    )
    return np.concatenate([np.clip(rgb, 0, 1), np.ones((len(tri), 1))], axis=1)


def _box_faces(lo, hi, cells=(1, 1, 1)):
    """Triangles of a box, each side split into a grid (small faces sort better in depth)."""
    from .geometry.primitives import box

    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    m = box(hi - lo, max_edge=float(np.min((hi - lo) / np.asarray(cells))))
    return (np.asarray(m.vertices) + (lo + hi) / 2)[np.asarray(m.faces)]


def _shadow_polygon(verts: np.ndarray, ground: float):
    """Convex outline of the mesh projected along the key light onto z = ground."""
    from scipy.spatial import ConvexHull

    t = (verts[:, 2] - ground) / _SUN[2]
    p = verts[:, :2] - t[:, None] * _SUN[:2]
    try:
        hull = ConvexHull(p)
    except Exception:
        return None
    return p[hull.vertices]


class _Camera:
    """Fixed camera framing every body over the whole animation."""

    def __init__(self, drawables, ground, elev, azim):
        allv = np.concatenate([d.vertices.reshape(-1, 3) for d in drawables])
        lo, hi = allv.min(0), allv.max(0)
        for d in drawables:
            for plo, phi in d.pedestals:
                lo = np.minimum(lo, plo)
                hi = np.maximum(hi, phi)
        if ground is not None:
            lo[2] = min(lo[2], ground)
        span = np.maximum(hi - lo, 1e-6)
        pad = 0.08 * float(np.max(span))
        lo, hi = lo - pad, hi + pad
        if ground is not None:
            lo[2] = ground
        self.lo, self.hi = lo, hi
        self.obj_lo, self.obj_hi = lo + pad, hi - pad
        if ground is not None:
            self.obj_lo[2] = ground
        self.zoom = 1.0
        self.elev, self.azim = elev, azim
        self.center = (lo + hi) / 2
        self.radius = 0.5 * float(np.linalg.norm(hi - lo))
        e, a = np.radians(elev), np.radians(azim)
        self.dir = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
        self.ground = ground
        # the floor reaches beyond the framed box and fades out
        g = 0.5 * float(np.max((hi - lo)[:2])) + 0.6 * float(np.max(span))
        self.glo = self.center[:2] - g
        self.ghi = self.center[:2] + g


def _ground_tiles(cam: _Camera, z: float):
    span = float(np.max(cam.ghi - cam.glo))
    tile = 10 ** np.floor(np.log10(span / 6))
    if span / tile > 14:
        tile *= 2.5 if span / (tile * 2.5) > 6 else 2
    x = np.arange(np.floor(cam.glo[0] / tile), np.ceil(cam.ghi[0] / tile)) * tile
    y = np.arange(np.floor(cam.glo[1] / tile), np.ceil(cam.ghi[1] / tile)) * tile
    polys, colors = [], []
    for i, x0 in enumerate(x):
        for j, y0 in enumerate(y):
            polys.append(
                [[x0, y0, z], [x0 + tile, y0, z], [x0 + tile, y0 + tile, z], [x0, y0 + tile, z]]
            )
            # fade tiles towards the edge
            c = np.array([0.86, 0.87, 0.89]) if (i + j) % 2 else np.array([0.78, 0.79, 0.82])
            colors.append(c)
    polys = np.array(polys)
    d = np.linalg.norm(polys.mean(1)[:, :2] - cam.center[:2], axis=1) / (span / 2)
    fade = np.clip(1.25 - d, 0, 1)[:, None]
    bg = np.array([0.97, 0.97, 0.98])
    colors = np.array(colors) * fade + bg * (1 - fade)
    return polys, colors


def _draw(ax, drawables, f: int, cam: _Camera, label: str | None):
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    ax.cla()
    ax.set_autoscale_on(False)  # limits are set below; autoscaling huge floors overflows
    ax.set_axis_off()
    ax.set_proj_type("persp", focal_length=0.35)
    ax.view_init(elev=cam.elev, azim=cam.azim)
    if cam.ground is not None:
        polys, colors = _ground_tiles(cam, cam.ground)
        ax.add_collection3d(
            Poly3DCollection(polys, facecolors=colors, edgecolors=colors, linewidths=0.3, zorder=0)
        )
        shadows = []
        for d in drawables:
            s = _shadow_polygon(d.vertices[f], cam.ground)
            if s is not None:
                shadows.append(np.column_stack([s, np.full(len(s), cam.ground + 1e-4)]))
            for lo, hi in d.pedestals:
                base = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
                pts = np.column_stack([base, np.full(4, hi[2])])
                s = _shadow_polygon(
                    np.vstack([pts, np.column_stack([base, np.full(4, cam.ground)])]), cam.ground
                )
                if s is not None:
                    shadows.append(np.column_stack([s, np.full(len(s), cam.ground + 1e-4)]))
        if shadows:
            ax.add_collection3d(
                Poly3DCollection(
                    shadows, facecolors=(0.1, 0.1, 0.15, 0.28), edgecolors="none", zorder=1
                )
            )
    for poly in cam.plane_polys:
        col = _shade(poly[None, :3], (0.78, 0.74, 0.68), cam.dir)[0]
        col[3] = 0.85
        ax.add_collection3d(
            Poly3DCollection(
                [poly],
                facecolors=[col],
                edgecolors=[(0.35, 0.37, 0.42, 1.0)],
                linewidths=1.0,
                zorder=1.5,
            )
        )
    tris, cols = [], []
    for d in drawables:
        t = d.vertices[f][d.faces]
        tris.append(t)
        cols.append(_shade(t, d.color, cam.dir))
        for plo, phi in d.pedestals:
            lo, hi = np.array(plo, float), np.array(phi, float)
            if cam.ground is not None:
                lo[2] = cam.ground
            b = _box_faces(lo, hi, cells=(4, 4, 8))
            tris.append(b)
            cols.append(_shade(b, (0.45, 0.47, 0.52), cam.dir))
    tris = np.concatenate(tris)
    cols = np.concatenate(cols)
    # keep only faces turned towards the camera (closed meshes): half the work, fewer sorting errors
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    eye = cam.center + cam.dir * cam.radius * 6
    front = np.einsum("ij,ij->i", n, eye - tris.mean(1)) > 0
    # edges in the face colour hide the hairline seams antialiasing leaves between triangles
    ax.add_collection3d(
        Poly3DCollection(
            tris[front], facecolors=cols[front], edgecolors=cols[front], linewidths=0.25, zorder=2
        )
    )
    ax.set_xlim(cam.lo[0], cam.hi[0])
    ax.set_ylim(cam.lo[1], cam.hi[1])
    ax.set_zlim(cam.lo[2], cam.hi[2])
    ax.set_box_aspect(tuple(cam.hi - cam.lo), zoom=cam.zoom)
    if label:
        ax.figure.texts.clear()
        ax.figure.text(
            0.03,
            0.94,
            label,
            fontsize=11,
            color=(0.25, 0.25, 0.3),
            family="DejaVu Sans Mono",
            va="top",
        )


def _fit(fig, ax, cam: _Camera, fill=(0.9, 0.8)):
    """Zoom and shift the axes so the bodies' box (over all frames) fills ``fill`` of the
    picture, centred (a little low, leaving room for the label)."""
    from mpl_toolkits.mplot3d import proj3d

    lo, hi = cam.obj_lo, cam.obj_hi
    corners = np.array(
        [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    )
    W, H = fig.get_size_inches() * fig.dpi
    for _ in range(3):
        fig.canvas.draw()
        x2, y2, _ = proj3d.proj_transform(
            corners[:, 0], corners[:, 1], corners[:, 2], ax.get_proj()
        )
        px = ax.transData.transform(np.column_stack([x2, y2]))
        bw, bh = np.ptp(px[:, 0]), np.ptp(px[:, 1])
        s = min(fill[0] * W / max(bw, 1e-9), fill[1] * H / max(bh, 1e-9))
        cam.zoom *= s
        ax.set_box_aspect(tuple(cam.hi - cam.lo), zoom=cam.zoom)
        pos = ax.get_position()
        acx, acy = (pos.x0 + pos.x1) / 2 * W, (pos.y0 + pos.y1) / 2 * H
        ccx, ccy = px[:, 0].mean(), px[:, 1].mean()
        # after scaling about the axes centre, the content centre sits here:
        ncx, ncy = acx + s * (ccx - acx), acy + s * (ccy - acy)
        dx, dy = (W / 2 - ncx) / W, (0.47 * H - ncy) / H
        ax.set_position([pos.x0 + dx, pos.y0 + dy, pos.width, pos.height])


def _plane_polygon(normal, offset, lo, hi):
    """Polygon where the plane normal·x = offset cuts the box [lo, hi] (None if it misses)."""
    n = np.asarray(normal, float)
    n = n / np.linalg.norm(n)
    d = offset / np.linalg.norm(normal)
    corners = np.array(
        [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    )
    edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
    pts = []
    for a, b in edges:
        sa, sb = corners[a] @ n - d, corners[b] @ n - d
        if sa == sb:
            continue
        t = sa / (sa - sb)
        if 0 <= t <= 1:
            pts.append(corners[a] + t * (corners[b] - corners[a]))
    if len(pts) < 3:
        return None
    pts = np.array(pts)
    c = pts.mean(0)
    u = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    ang = np.arctan2((pts - c) @ v, (pts - c) @ u)
    poly = pts[np.argsort(ang)]
    # wind it counter-clockwise seen from the side the normal points to
    if np.cross(poly[1] - poly[0], poly[2] - poly[0]) @ n < 0:
        poly = poly[::-1]
    return poly


def render_frames(
    drawables,
    frames,
    *,
    ground=0.0,
    planes=(),
    size=(480, 360),
    elev=18.0,
    azim=-62.0,
    labels=None,
    dpi=100,
    zoom=1.0,
):
    """Render the given frame indices; returns a list of (H, W, 3) uint8 images.

    ``planes``: other collision planes as (normal, offset), drawn where they cut the box the
    bodies move in (ramps, walls)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    cam = _Camera(drawables, ground, elev, azim)
    cam.plane_polys = []
    for n, off in planes:
        lo = cam.obj_lo.copy()
        hi = cam.obj_hi.copy()
        m = 0.15 * float(np.max(hi - lo))
        lo[:2] -= m
        hi[:2] += m
        poly = _plane_polygon(n, off, lo, hi)
        if poly is not None:
            cam.plane_polys.append(poly)
    fig = plt.figure(figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi)
    fig.patch.set_facecolor(_BG)
    # the axes reach beyond the picture so that fitting (zoom and shift) never clips
    ax = fig.add_axes([-0.5, -0.5, 2.0, 2.0], projection="3d", computed_zorder=False)
    cam.zoom = zoom
    ax.set_facecolor(_BG)
    images = []
    try:
        for k, f in enumerate(frames):
            _draw(ax, drawables, int(f), cam, None if labels is None else labels[k])
            if k == 0:
                _fit(fig, ax, cam)
            fig.canvas.draw()
            images.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    finally:
        plt.close(fig)
    return images


def write_strip(path, drawables, times, *, count=6, ground=0.0, title=None, **kw):
    """PNG strip of ``count`` frames evenly spaced in time, labelled with their times."""
    from PIL import Image, ImageDraw

    nf = len(times)
    frames = np.unique(np.round(np.linspace(0, nf - 1, min(count, nf))).astype(int))
    imgs = render_frames(
        drawables, frames, ground=ground, labels=[f"t = {times[f]:.2f} s" for f in frames], **kw
    )
    h, w, _ = imgs[0].shape
    top = 32 if title else 0
    strip = Image.new("RGB", (w * len(imgs), h + top), (247, 247, 250))
    for k, im in enumerate(imgs):
        strip.paste(Image.fromarray(im), (k * w, top))
    if title:
        ImageDraw.Draw(strip).text((14, 8), title, fill=(50, 50, 60), font=_font(17))
    strip.save(path)
    return path


def write_gif(path, drawables, times, *, fps=20, ground=0.0, max_frames=60, **kw):
    """Animated GIF at about ``fps`` frames per second of simulated time (at most
    ``max_frames`` frames)."""
    from PIL import Image

    nf = len(times)
    dur = float(times[-1] - times[0]) if nf > 1 else 0.0
    want = int(min(max_frames, max(2, round(dur * fps) + 1)))
    frames = np.unique(np.round(np.linspace(0, nf - 1, min(want, nf))).astype(int))
    imgs = render_frames(
        drawables, frames, ground=ground, labels=[f"t = {times[f]:.2f} s" for f in frames], **kw
    )
    pil = [Image.fromarray(im).quantize(colors=192, method=Image.Quantize.MEDIANCUT) for im in imgs]
    delay = int(round(1000 * dur / max(len(frames) - 1, 1))) if len(frames) > 1 else 100
    pil[0].save(
        path, save_all=True, append_images=pil[1:], duration=max(delay, 20), loop=0, optimize=False
    )
    return path


def particle_mesh(X: np.ndarray, Q: np.ndarray, radii: np.ndarray):
    """Particles as low-poly ellipsoids: per-frame vertices (F, N·v, 3) and faces, for bodies
    drawn without a skinned mesh."""
    import trimesh
    from scipy.spatial.transform import Rotation

    ico = trimesh.creation.icosphere(subdivisions=1)
    u, f = np.asarray(ico.vertices), np.asarray(ico.faces)
    F, N = X.shape[:2]
    R = Rotation.from_quat(Q.reshape(-1, 4)).as_matrix().reshape(F, N, 3, 3)
    local = u[None, :, :] * radii[:, None, :]  # (N, v, 3)
    v = np.einsum("fnij,nvj->fnvi", R, local) + X[:, :, None, :]
    faces = (f[None] + (np.arange(N) * len(u))[:, None, None]).reshape(-1, 3)
    return v.reshape(F, -1, 3), faces


def _font(size: int):
    from PIL import ImageFont

    try:
        import matplotlib

        path = Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans.ttf"
        return ImageFont.truetype(str(path), size)
    except Exception:
        return ImageFont.load_default()
