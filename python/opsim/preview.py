"""Offscreen previews of a simulation: a PNG strip of frames and an animated GIF.

A small z-buffer rasteriser in numpy (no display, no OpenGL): the skinned meshes are drawn
with per-vertex Blinn–Phong shading (one directional key light plus a fill light, a rim term)
interpolated over each triangle, 2×2 supersampled; under them a checkered ground that fades
out, soft drop shadows (the meshes projected along a steep light onto the ground), a pedestal
where a body is pinned and the other collision planes (ramps, walls) where they cut the box the
bodies move in. The camera (perspective, fixed) frames every body over the whole animation, so
nothing leaves the picture; everything that does not move (ground, planes, pedestals) is drawn
once. Pillow writes the PNG and the GIF.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["PALETTE", "Drawable", "Renderer", "render_frames", "write_gif", "write_strip"]

_KEY = np.array([-0.45, -0.75, 0.85])
_KEY = _KEY / np.linalg.norm(_KEY)
_FILL = np.array([0.8, 0.3, 0.35])
_FILL = _FILL / np.linalg.norm(_FILL)
# shadows fall along a steeper light than the key, so they stay under the bodies
_SUN = np.array([-0.2, -0.3, 1.0])
_SUN = _SUN / np.linalg.norm(_SUN)
_BG = np.array([0.97, 0.97, 0.98])
_SHADOW = np.array([0.1, 0.1, 0.15], np.float32)
_TILES = np.array([[0.86, 0.87, 0.89], [0.78, 0.79, 0.82]], np.float32)

#: Default colours of bodies, in the order they appear in a scene.
PALETTE = [
    (0.93, 0.33, 0.25),  # jelly red
    (0.25, 0.55, 0.86),  # blue
    (0.98, 0.76, 0.18),  # duck yellow
    (0.35, 0.74, 0.42),  # green
    (0.66, 0.45, 0.82),  # violet
    (0.95, 0.55, 0.15),  # orange
]


#: Colour of colliders in the previews (the viewer draws them in the same hue).
COLLIDER_COLOR = (0.16, 0.65, 0.69)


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


def _shade(normals: np.ndarray, color, cam_dir) -> np.ndarray:
    """RGB (…, 3) for unit normals (…, 3) of a surface of ``color``."""
    key = np.clip(normals @ _KEY, 0, None)[..., None]
    fill = np.clip(normals @ _FILL, 0, None)[..., None]
    h = _KEY + cam_dir
    h = h / np.linalg.norm(h)
    spec = (np.clip(normals @ h, 0, None) ** 40)[..., None]
    rim = (np.clip(1 - np.abs(normals @ cam_dir), 0, 1) ** 3)[..., None]
    c = np.asarray(color, float)
    return np.clip(c * (0.28 + 0.68 * key + 0.22 * fill) + 0.35 * spec + 0.12 * rim, 0, 1)


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    tri = v[f]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def _box_triangles(lo, hi) -> np.ndarray:
    """(12, 3, 3) outward-wound triangles of the box [lo, hi]."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    c = np.array(
        [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    )
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = [(q[0], q[1], q[2]) for q in quads] + [(q[0], q[2], q[3]) for q in quads]
    return c[np.array(tris)]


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


class _Camera:
    """Perspective camera at (elev, azim) degrees, framing the bodies' box over all frames so
    that it fills 90 % × 80 % of the picture (centred a little low, leaving room for a label)."""

    def __init__(self, lo, hi, ground, elev, azim, width, height, zoom=1.0, fill=(0.9, 0.8)):
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        self.obj_lo, self.obj_hi = lo, hi
        self.center = (lo + hi) / 2
        self.radius = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-6)
        e, a = np.radians(elev), np.radians(azim)
        self.dir = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
        self.eye = self.center + self.dir * self.radius * 3.2
        w = -self.dir
        up = np.array([0.0, 0.0, 1.0])
        u = np.cross(w, up)
        if np.linalg.norm(u) < 1e-9:  # looking straight down or up
            u = np.array([1.0, 0.0, 0.0])
        self.u = u / np.linalg.norm(u)
        self.v = np.cross(self.u, w)
        self.w = w
        self.W, self.H = int(width), int(height)
        self.ground = ground
        corners = np.array(
            [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        )
        q = corners - self.eye
        xc, yc, zc = q @ self.u, q @ self.v, q @ self.w
        px, py = xc / zc, yc / zc
        bw, bh = max(np.ptp(px), 1e-9), max(np.ptp(py), 1e-9)
        self.scale = zoom * min(fill[0] * self.W / bw, fill[1] * self.H / bh)
        self.cx = self.W / 2 - self.scale * (px.max() + px.min()) / 2
        self.cy = 0.53 * self.H + self.scale * (py.max() + py.min()) / 2
        span = np.maximum(hi - lo, 1e-6)
        g = 0.5 * float(np.max((hi - lo)[:2])) + 0.6 * float(np.max(span))
        self.glo = self.center[:2] - g
        self.ghi = self.center[:2] + g

    def project(self, p: np.ndarray):
        """(…, 3) points → pixel x, pixel y, depth (distance along the view axis)."""
        q = p - self.eye
        zc = np.maximum(q @ self.w, 1e-9)
        return (
            self.cx + self.scale * (q @ self.u) / zc,
            self.cy - self.scale * (q @ self.v) / zc,
            zc,
        )

    def ray(self, xs: np.ndarray, ys: np.ndarray, axis: int) -> np.ndarray:
        """(H, W) component ``axis`` of the view directions through pixels (xs, ys) (unit
        depth along the view axis), float32."""
        a = ((xs - self.cx) / self.scale).astype(np.float32)
        b = (-(ys - self.cy) / self.scale).astype(np.float32)
        return (
            a[None, :] * np.float32(self.u[axis])
            + b[:, None] * np.float32(self.v[axis])
            + np.float32(self.w[axis])
        )


class _Canvas:
    """Colour and depth buffers of one supersampled frame."""

    def __init__(self, W: int, H: int):
        self.W, self.H = W, H
        self.rgb = np.empty((H * W, 3), np.float32)
        self.rgb[:] = _BG
        self.depth = np.full(H * W, np.inf, np.float32)

    def copy(self) -> _Canvas:
        c = _Canvas.__new__(_Canvas)
        c.W, c.H, c.rgb, c.depth = self.W, self.H, self.rgb.copy(), self.depth.copy()
        return c


def _fragments(W: int, H: int, x, y, z, budget=1_000_000):
    """Pixels of a W × H picture covered by screen triangles.

    x, y: (T, 3) pixel coordinates of the corners (pixel (i, j) has its centre at
    (i + ½, j + ½)), z: (T, 3) depths. Returns (triangle, pixel index j·W + i, barycentrics
    (n, 3), depth), or None when nothing is covered. Triangles are grouped by the size of
    their bounding box and tested against a block of pixels of that size at once with the
    edge functions (each linear in the pixel), so no per-pixel index arithmetic is needed."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    z = np.asarray(z, float)
    area = (x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0]) - (x[:, 2] - x[:, 0]) * (y[:, 1] - y[:, 0])
    x0 = np.floor(x.min(1) - 0.5)
    y0 = np.floor(y.min(1) - 0.5)
    sw = np.ceil(x.max(1) - 0.5) - x0 + 1  # bounding-box width and height in pixels
    sh = np.ceil(y.max(1) - 0.5) - y0 + 1
    ok = (
        (np.abs(area) > 1e-12)
        & np.all(z > 1e-9, axis=1)
        & (x0 + sw > 0)
        & (x0 < W)
        & (y0 + sh > 0)
        & (y0 < H)
    )
    border = (x0 < 0) | (y0 < 0) | (x0 + sw > W) | (y0 + sh > H)
    safe = np.where(ok, area, 1.0)
    # edge functions e_i(p) = A_i p_x + B_i p_y + C_i over the area: the barycentrics
    i1, i2 = [1, 2, 0], [2, 0, 1]
    A = (y[:, i1] - y[:, i2]) / safe[:, None]
    B = (x[:, i2] - x[:, i1]) / safe[:, None]
    C = (x[:, i1] * y[:, i2] - x[:, i2] * y[:, i1]) / safe[:, None]
    D = A * (x0[:, None] + 0.5) + B * (y0[:, None] + 0.5) + C  # at the block's first pixel
    A32, B32, D32 = A.astype(np.float32), B.astype(np.float32), D.astype(np.float32)
    iz = 1.0 / np.where(z > 1e-9, z, 1.0)
    start = (y0 * W + x0).astype(np.int64)
    out_t, out_p, out_b0, out_b1 = [], [], [], []

    def block(t, dx, dy, off):
        # triangles t against the pixels (x0 + dx, y0 + dy) of each one's block
        b0 = A32[t, 0:1] * dx
        b0 += B32[t, 0:1] * dy
        b0 += D32[t, 0:1]
        b1 = A32[t, 1:2] * dx
        b1 += B32[t, 1:2] * dy
        b1 += D32[t, 1:2]
        m = b0 >= -1e-6
        m &= b1 >= -1e-6
        m &= (b0 + b1) <= 1 + 1e-6
        if border[t].any():
            bx = x0[t][:, None] + dx
            by = y0[t][:, None] + dy
            m &= (bx >= 0) & (bx < W) & (by >= 0) & (by < H)
        r, c = np.nonzero(m)
        if len(r):
            out_t.append(t[r])
            out_p.append(start[t][r] + off[c])
            out_b0.append(b0[r, c])
            out_b1.append(b1[r, c])

    # blocks of w × h pixels (sizes rounded up to a few steps); large triangles one by one
    sizes = np.array([2, 3, 4, 5, 6, 8, 10, 12, 16, 20, 24, 32, 48, 64])
    bw = sizes[np.minimum(np.searchsorted(sizes, sw), len(sizes) - 1)]
    bh = sizes[np.minimum(np.searchsorted(sizes, sh), len(sizes) - 1)]
    small = ok & (sw <= 64) & (sh <= 64)
    key = bw * 1000 + bh
    for kv in np.unique(key[small]):
        tris = np.flatnonzero(small & (key == kv))
        w_, h_ = int(kv // 1000), int(kv % 1000)
        dx = np.tile(np.arange(w_, dtype=np.float32), h_)
        dy = np.repeat(np.arange(h_, dtype=np.float32), w_)
        off = (dy * W + dx).astype(np.int64)
        step = max(1, budget // (w_ * h_))
        for k in range(0, len(tris), step):
            block(tris[k : k + step], dx, dy, off)
    for t in np.flatnonzero(ok & ~small):  # large ones, clipped to the picture
        xs = np.arange(max(x0[t], 0), min(x0[t] + sw[t], W)) - x0[t]
        ys = np.arange(max(y0[t], 0), min(y0[t] + sh[t], H)) - y0[t]
        rows = max(1, budget // max(len(xs), 1))
        for k in range(0, len(ys), rows):
            yy = ys[k : k + rows]
            dx = np.tile(xs, len(yy)).astype(np.float32)
            dy = np.repeat(yy, len(xs)).astype(np.float32)
            block(np.array([t]), dx, dy, (dy.astype(np.int64) * W + dx.astype(np.int64)))
    if not out_t:
        return None
    tid = np.concatenate(out_t)
    pix = np.concatenate(out_p)
    b0 = np.concatenate(out_b0).astype(float)
    b1 = np.concatenate(out_b1).astype(float)
    b = np.column_stack([b0, b1, 1.0 - b0 - b1])
    depth = 1.0 / np.einsum("ij,ij->i", b, iz[tid])  # 1/z is linear in screen space
    return tid, pix, b, depth


def _draw(canvas: _Canvas, x, y, z, colors, alpha: float = 1.0):
    """Z-buffered triangles; ``colors`` (T, 3, 3) per vertex (interpolated) or (T, 3)."""
    fr = _fragments(canvas.W, canvas.H, x, y, z)
    if fr is None:
        return
    tid, pix, b, depth = fr
    depth = depth.astype(np.float32)
    # nearest fragment per pixel (ties: any of them)
    np.minimum.at(canvas.depth, pix, depth)
    win = depth <= canvas.depth[pix]
    pix, tid, b = pix[win], tid[win], b[win].astype(np.float32)
    cols = np.asarray(colors, np.float32)
    c = np.einsum("ij,ijk->ik", b, cols[tid]) if cols.ndim == 3 else cols[tid]
    if alpha < 1:
        c = alpha * c + (1 - alpha) * canvas.rgb[pix]
    canvas.rgb[pix] = c


def _coverage(W, H, x, y, z) -> np.ndarray:
    """(H·W,) bool: pixels covered by any of the triangles (no depth test)."""
    m = np.zeros(W * H, bool)
    fr = _fragments(W, H, x, y, z)
    if fr is not None:
        m[fr[1]] = True
    return m


class Renderer:
    """Renders frames of a list of :class:`Drawable` with a fixed camera; the static part of
    the picture (background, ground, planes, pedestals) is drawn once. ``supersample``: 2
    renders 2 × 2 samples per pixel (smooth edges), 1 one sample (4× less work)."""

    def __init__(
        self,
        drawables,
        *,
        ground=0.0,
        planes=(),
        size=(480, 360),
        elev=18.0,
        azim=-62.0,
        zoom=1.0,
        supersample=2,
    ):
        from scipy.sparse import csr_matrix

        self.drawables = list(drawables)
        # vertex × face incidence: vertex normals as one sparse product per frame
        self._incidence = []
        for d in self.drawables:
            fc = np.asarray(d.faces)
            nv = np.asarray(d.vertices).shape[1]
            rows = fc.reshape(-1)
            cols = np.repeat(np.arange(len(fc)), 3)
            self._incidence.append(
                csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(nv, len(fc)))
            )
        self.size = (int(size[0]), int(size[1]))
        if supersample not in (1, 2):
            raise ValueError(f"supersample: expected 1 or 2, got {supersample!r}")
        self.ss = ss = int(supersample)
        W, H = self.size[0] * ss, self.size[1] * ss
        allv = np.concatenate([np.asarray(d.vertices).reshape(-1, 3) for d in self.drawables])
        lo, hi = allv.min(0), allv.max(0)
        for d in self.drawables:
            for plo, phi in d.pedestals:
                lo = np.minimum(lo, plo)
                hi = np.maximum(hi, phi)
        if ground is not None:
            lo[2] = min(lo[2], ground)
            hi[2] = max(hi[2], ground)
        self.ground = ground
        cam = _Camera(lo, hi, ground, elev, azim, W, H, zoom=zoom)
        self.cam = cam
        base = _Canvas(W, H)
        self._ground_mask = np.zeros(W * H, bool)
        if ground is not None:
            self._draw_ground(base)
        for n, off in planes:
            plo, phi = cam.obj_lo.copy(), cam.obj_hi.copy()
            m = 0.15 * float(np.max(phi - plo))
            plo[:2] -= m
            phi[:2] += m
            poly = _plane_polygon(n, off, plo, phi)
            if poly is None:
                continue
            tri = np.array([[poly[0], poly[i], poly[i + 1]] for i in range(1, len(poly) - 1)])
            nn = np.asarray(n, float) / np.linalg.norm(n)
            col = np.tile(_shade(nn, (0.78, 0.74, 0.68), cam.dir), (len(tri), 1))
            x, y, z = cam.project(tri)
            _draw(base, x, y, z, col, alpha=0.85)
            self._outline(base, poly)
        for d in self.drawables:
            for plo, phi in d.pedestals:
                lo_, hi_ = np.array(plo, float), np.array(phi, float)
                if ground is not None:
                    lo_[2] = ground
                tri = _box_triangles(lo_, hi_)
                fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
                fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
                x, y, z = cam.project(tri)
                _draw(base, x, y, z, _shade(fn, (0.45, 0.47, 0.52), cam.dir))
        if ground is not None:  # ground pixels still showing after planes and pedestals
            self._ground_mask &= base.depth == self._ground_depth
        self.base = base
        # shadows of the (static) pedestals
        self._static_shadow = self._shadow_mask(
            [_box_triangles(*self._pedestal_box(p)) for d in self.drawables for p in d.pedestals]
        )

    def _pedestal_box(self, p):
        lo_, hi_ = np.array(p[0], float), np.array(p[1], float)
        if self.ground is not None:
            lo_[2] = self.ground
        return lo_, hi_

    def _draw_ground(self, canvas: _Canvas):
        cam, g = self.cam, self.ground
        W, H = canvas.W, canvas.H
        xs, ys = np.arange(W) + 0.5, np.arange(H) + 0.5
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.float32(g - cam.eye[2]) / cam.ray(xs, ys, 2)
        hit = np.isfinite(t) & (t > 0)
        t = np.where(hit, t, np.float32(0))
        px = np.float32(cam.eye[0]) + t * cam.ray(xs, ys, 0)
        py = np.float32(cam.eye[1]) + t * cam.ray(xs, ys, 1)
        inside = hit & (px >= cam.glo[0]) & (px <= cam.ghi[0])
        inside &= (py >= cam.glo[1]) & (py <= cam.ghi[1])
        span = float(np.max(cam.ghi - cam.glo))
        tile = 10 ** np.floor(np.log10(span / 6))
        if span / tile > 14:
            tile *= 2.5 if span / (tile * 2.5) > 6 else 2
        m = inside.reshape(-1)
        px, py, t = px.reshape(-1)[m], py.reshape(-1)[m], t.reshape(-1)[m]
        parity = (np.floor(px / np.float32(tile)) + np.floor(py / np.float32(tile))) % 2
        col = np.where(parity[:, None] > 0, _TILES[0], _TILES[1])
        dist = np.hypot(px - np.float32(cam.center[0]), py - np.float32(cam.center[1]))
        fade = np.clip(1.25 - dist / np.float32(span / 2), 0, 1)[:, None]
        canvas.rgb[m] = col * fade + _BG.astype(np.float32) * (1 - fade)
        depth = np.full(W * H, np.inf, np.float32)
        depth[m] = t
        canvas.depth[m] = t
        self._ground_mask = m.copy()
        self._ground_depth = depth

    def _outline(self, canvas: _Canvas, poly):
        """The plane polygon's edges as a thin dark line (drawn before the bodies)."""
        x, y, z = self.cam.project(np.vstack([poly, poly[:1]]))
        W, H = canvas.W, canvas.H
        img = canvas.rgb.reshape(H, W, 3)
        for i in range(len(poly)):
            n = int(max(abs(x[i + 1] - x[i]), abs(y[i + 1] - y[i]), 1)) * 2
            s = np.linspace(0, 1, n)
            for o in (-0.75, 0.0, 0.75):
                xs = np.round(x[i] + s * (x[i + 1] - x[i]) + o).astype(int)
                ys = np.round(y[i] + s * (y[i + 1] - y[i]) + o).astype(int)
                ok = (xs >= 0) & (xs < W) & (ys >= 0) & (ys < H)
                img[ys[ok], xs[ok]] = (0.35, 0.37, 0.42)

    def _shadow_mask(self, point_sets) -> np.ndarray | None:
        """Soft shadow (H, W) in [0, 1] at output resolution: for each set of points (a body,
        a pedestal) the convex outline of its projection along the shadow light onto the
        ground, blurred."""
        from PIL import Image, ImageDraw, ImageFilter
        from scipy.spatial import ConvexHull

        if self.ground is None or not point_sets:
            return None
        ss = self.ss
        W, H = self.base.W // ss, self.base.H // ss
        im = Image.new("L", (W, H), 0)
        draw = ImageDraw.Draw(im)
        for pts in point_sets:
            pts = np.asarray(pts, float).reshape(-1, 3)
            if len(pts) > 1500:  # a soft shadow's outline does not need every vertex
                pts = pts[:: len(pts) // 1000]
            t = (pts[:, 2] - self.ground) / _SUN[2]
            p = pts - t[:, None] * _SUN
            p[:, 2] = self.ground
            x, y, z = self.cam.project(p)
            if np.any(z <= 1e-6):
                continue
            xy = np.column_stack([x / ss, y / ss])
            try:
                hull = xy[ConvexHull(xy).vertices]
            except Exception:  # flat or degenerate outline: no shadow
                continue
            draw.polygon([tuple(q) for q in hull.tolist()], fill=255)
        im = im.filter(ImageFilter.GaussianBlur(0.9))
        return np.asarray(im, np.float32) / 255.0

    def render(self, f: int, label: str | None = None) -> np.ndarray:
        """Frame ``f`` as an (H, W, 3) uint8 image."""
        cam = self.cam
        c = self.base.copy()
        W, H = self.size
        if self.ground is not None:
            m = self._shadow_mask([d.vertices[f] for d in self.drawables])
            if self._static_shadow is not None:
                m = np.maximum(m, self._static_shadow)
            # darken the ground where the (low-resolution) shadow falls
            jj, ii = np.nonzero(m > 1e-3)
            if len(jj):
                k = np.float32(0.28) * m[jj, ii].astype(np.float32)
                ss = self.ss
                sub = np.arange(ss)
                rows = (jj[:, None] * ss + sub)[:, :, None]
                cols = (ii[:, None] * ss + sub)[:, None, :]
                pix = (rows * (W * ss) + cols).reshape(len(jj), -1)
                kk = np.repeat(k, ss * ss)
                pix = pix.reshape(-1)
                g = self._ground_mask[pix]
                pix, kk = pix[g], kk[g][:, None]
                c.rgb[pix] = c.rgb[pix] * (1 - kk) + kk * _SHADOW
        for d, inc in zip(self.drawables, self._incidence):
            v = np.asarray(d.vertices[f], float)
            faces = np.asarray(d.faces)
            tri = v[faces]
            fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            n = inc @ fn  # area-weighted vertex normals
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
            # keep the faces turned towards the camera (closed meshes): half the work
            front = np.einsum("ij,ij->i", fn, cam.eye - tri[:, 0]) > 0
            faces = faces[front]
            x, y, z = cam.project(v)
            col = _shade(n, d.color, cam.dir)
            _draw(c, x[faces], y[faces], z[faces], col[faces])
        a = c.rgb.reshape(H * self.ss, W * self.ss, 3)
        if self.ss == 2:
            a = (a[0::2, 0::2] + a[1::2, 0::2] + a[0::2, 1::2] + a[1::2, 1::2]) * 0.25
        out = (np.clip(a, 0, 1) * 255 + 0.5).astype(np.uint8)
        if label:
            from PIL import Image, ImageDraw

            im = Image.fromarray(out)
            ImageDraw.Draw(im).text(
                (int(0.03 * W), int(0.04 * H)), label, fill=(64, 64, 76), font=_font(15, mono=True)
            )
            out = np.asarray(im)
        return out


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
    dpi=None,
    zoom=1.0,
    progress=None,
):
    """Render the given frame indices; returns a list of (H, W, 3) uint8 images.

    ``planes``: other collision planes as (normal, offset), drawn where they cut the box the
    bodies move in (ramps, walls). ``progress``: called once per rendered frame. ``dpi`` is
    accepted for compatibility and ignored."""
    r = Renderer(
        drawables, ground=ground, planes=planes, size=size, elev=elev, azim=azim, zoom=zoom
    )
    images = []
    for k, f in enumerate(frames):
        images.append(r.render(int(f), None if labels is None else labels[k]))
        if progress is not None:
            progress()
    return images


def strip_frames(nf: int, count: int) -> np.ndarray:
    """Indices of the ``count`` frames of the strip, evenly spaced in time."""
    return np.unique(np.round(np.linspace(0, nf - 1, min(count, nf))).astype(int))


def gif_frames(times, fps: float, max_frames: int) -> np.ndarray:
    """Indices of the GIF's frames: about ``fps`` per simulated second, at most
    ``max_frames``, evenly spaced, first and last included."""
    nf = len(times)
    dur = float(times[-1] - times[0]) if nf > 1 else 0.0
    want = int(min(max_frames, max(2, round(dur * fps) + 1)))
    return np.unique(np.round(np.linspace(0, nf - 1, min(want, nf))).astype(int))


def compose_strip(path, images, title=None):
    """Save images side by side as a PNG strip, with an optional title line on top."""
    from PIL import Image, ImageDraw

    h, w, _ = images[0].shape
    top = 32 if title else 0
    strip = Image.new("RGB", (w * len(images), h + top), (247, 247, 250))
    for k, im in enumerate(images):
        strip.paste(Image.fromarray(im), (k * w, top))
    if title:
        ImageDraw.Draw(strip).text((14, 8), title, fill=(50, 50, 60), font=_font(17))
    strip.save(path)
    return path


def compose_gif(path, images, times, frames):
    """Save images as a looping GIF timed like the simulation."""
    from PIL import Image

    nf = len(times)
    dur = float(times[-1] - times[0]) if nf > 1 else 0.0
    pal = Image.fromarray(np.concatenate(images[:: max(1, len(images) // 4)], axis=0)).quantize(
        colors=192, method=Image.Quantize.MEDIANCUT
    )
    pil = [Image.fromarray(im).quantize(palette=pal, dither=Image.Dither.NONE) for im in images]
    delay = int(round(1000 * dur / max(len(frames) - 1, 1))) if len(frames) > 1 else 100
    pil[0].save(
        path, save_all=True, append_images=pil[1:], duration=max(delay, 20), loop=0, optimize=False
    )
    return path


def write_strip(path, drawables, times, *, count=6, ground=0.0, title=None, **kw):
    """PNG strip of ``count`` frames evenly spaced in time, labelled with their times."""
    frames = strip_frames(len(times), count)
    imgs = render_frames(
        drawables, frames, ground=ground, labels=[f"t = {times[f]:.2f} s" for f in frames], **kw
    )
    return compose_strip(path, imgs, title)


def write_gif(path, drawables, times, *, fps=20, ground=0.0, max_frames=60, **kw):
    """Animated GIF at about ``fps`` frames per second of simulated time (at most
    ``max_frames`` frames)."""
    frames = gif_frames(times, fps, max_frames)
    imgs = render_frames(
        drawables, frames, ground=ground, labels=[f"t = {times[f]:.2f} s" for f in frames], **kw
    )
    return compose_gif(path, imgs, times, frames)


def collider_drawables(built, times) -> list:
    """The scene's colliders as :class:`Drawable` (grey-teal, no pedestals) at each frame's
    pose (:meth:`opsim.World.collider_pose` at ``times``): boxes, spheres, capsules, finite
    planes and meshes. Infinite plane colliders are left out (they have no outline to draw)."""
    from .viewer.geometry import collider_meshes, placed

    spec, w = built.scene, built.world
    out = []
    for k, (v, f) in enumerate(collider_meshes(spec, 1.0)):
        c = spec.colliders[k]
        if (
            c.primitive is not None
            and c.primitive["kind"] == "plane"
            and not c.primitive.get("size")
        ):
            continue
        frames = np.stack([placed(v, *w.collider_pose(k, float(t))) for t in times])
        out.append(Drawable(frames, f, COLLIDER_COLOR, [], c.name))
    return out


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


_FONTS: dict = {}


def _font(size: int, mono: bool = False):
    from PIL import ImageFont

    key = (size, mono)
    if key not in _FONTS:
        try:  # matplotlib's DejaVu fonts, found without importing matplotlib
            import importlib.util

            spec = importlib.util.find_spec("matplotlib")
            name = "DejaVuSansMono.ttf" if mono else "DejaVuSans.ttf"
            path = Path(spec.origin).parent / "mpl-data" / "fonts" / "ttf" / name
            _FONTS[key] = ImageFont.truetype(str(path), size)
        except Exception:
            _FONTS[key] = ImageFont.load_default()
    return _FONTS[key]
