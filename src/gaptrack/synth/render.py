"""Inverse-mapping renderer of planar textured quads, the synthetic studio's camera.

Every image sample casts the ray through its *distorted* pixel position (the lens model
of :class:`gaptrack.geometry.Camera` is inverted exactly), intersects the planes of the
candidate quads and keeps the nearest hit (a per-sample z-buffer); nothing is rasterised
as a polygon. Each pixel averages ``supersample x supersample`` samples on a regular grid
centred in the pixel (pixel centres at integers, pixel area ``[-0.5, 0.5]^2``), i.e. a box
filter, so the edges of a noise-free render sit where ``Camera.project`` puts them.

The static scene is rendered once per camera; :meth:`Renderer.render` re-renders only the
tiles that the moving quads may cover, with all quads, and averages the shutter samples
(motion blur). Radiance is albedo times the quad's ``shade`` (the scene builder's
lighting), plus a :class:`Gloss` highlight on glossy quads; :func:`finish` turns it into the
grey levels a camera records (defocus blur, exposure, light field, vignetting, noise).

Geometry is evaluated per sample in float32 in the camera frame: each quad is a plane
homography ``(a, b, z) = (p_a . d, p_b . d, c_z) / (n . d)`` of the ray ``d = (x, y, 1)``,
with float64 coefficients. The float32 rounding moves edges by ~1e-5 px.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Collection, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage

from gaptrack.errors import GeometryError, InputError
from gaptrack.geometry.camera import Camera
from gaptrack.tags.codebook import TAG_CELLS, tag_image

Z_NEAR_M = 1e-6
"""Quads are clipped at this camera-frame depth (metres) when culling."""

TILE_PX = 16
"""Side of the square pixel tiles used to cull quads and to select re-rendered regions."""

_BAND_SAMPLES = 1 << 21
_CACHE_BYTES = 64 << 20
_TILE_SLACK = 1e-6


def _vector(value: ArrayLike, name: str) -> NDArray[np.float64]:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise GeometryError(f"quad {name} must be a finite 3-vector, got shape {arr.shape}")
    return arr


@dataclass(frozen=True, eq=False)
class Gloss:
    """Blinn-Phong highlight of a point lamp on a glossy (laminated, varnished) quad.

    At a hit point with unit normal ``n``, unit directions ``l`` to the lamp and ``v`` to
    the camera and half vector ``h = (l + v) / |l + v|``, the quad adds radiance
    ``strength * (n . h)^shininess`` to its diffuse ``albedo * shade`` wherever both the
    lamp and the camera are in front of it: a bright spot where the quad mirrors the lamp
    into the camera, whatever the ink below (glare washes out black and white alike).
    The highlight is not multiplied by the albedo: a clear coat reflects the lamp itself.

    Attributes
    ----------
    strength : float
        Highlight radiance at its peak (1 = full scale at gain 1), >= 0.
    shininess : float
        Blinn exponent, > 0: the larger, the smaller and sharper the spot.
    lamp : ndarray, shape (3,)
        World position of the lamp (metres).
    bend : float
        Tilt (radians, < pi/2) of the normal at the quad's edge midpoints, linear in the
        texture coordinates: the normal field of a quad bent into a dome (a tag glued on a
        curved back), so the highlight covers part of it rather than all or nothing. Only
        the shading bends (normal mapping); the geometry, and so the truth, stays planar.
    """

    strength: float
    shininess: float
    lamp: NDArray[np.float64]
    bend: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "lamp", _vector(self.lamp, "lamp"))
        if not (np.isfinite(self.strength) and self.strength >= 0.0):
            raise GeometryError(f"gloss strength must be finite and >= 0, got {self.strength}")
        if not (np.isfinite(self.shininess) and self.shininess > 0.0):
            raise GeometryError(f"gloss shininess must be positive, got {self.shininess}")
        if not 0.0 <= self.bend < np.pi / 2:
            raise GeometryError(f"gloss bend must be in [0, pi/2) radians, got {self.bend}")


@dataclass(frozen=True, eq=False)
class Quad:
    """A planar textured parallelogram (world frame, metres).

    Attributes
    ----------
    origin : ndarray, shape (3,)
        World point at the texture's (row 0, column 0) corner.
    axis_u : ndarray, shape (3,)
        World vector spanning the texture columns (full width).
    axis_v : ndarray, shape (3,)
        World vector spanning the texture rows (full height).
    texture : ndarray, shape (H, W)
        Albedo in [0, 1]. Cell ``(i, j)`` covers ``origin + a axis_u + b axis_v`` for
        ``a`` in ``[j/W, (j+1)/W)``, ``b`` in ``[i/H, (i+1)/H)`` (nearest-cell lookup).
    shade : float
        Lighting multiplier (radiance = albedo * shade).
    two_sided : bool
        If False the quad is seen only from its front, the side ``axis_v x axis_u``
        points to; from there the texture appears unmirrored (columns along ``axis_u``
        to the right when ``axis_v`` points down the screen). A tag's front is its
        printed face (tag-frame +z).
    gloss : Gloss or None
        Specular highlight of the front face (None: matte).

    Quads compare by identity.
    """

    origin: NDArray[np.float64]
    axis_u: NDArray[np.float64]
    axis_v: NDArray[np.float64]
    texture: NDArray[np.float32]
    shade: float = 1.0
    two_sided: bool = True
    gloss: Gloss | None = None

    def __post_init__(self) -> None:
        for name in ("origin", "axis_u", "axis_v"):
            object.__setattr__(self, name, _vector(getattr(self, name), name))
        tex = np.asarray(self.texture)
        if tex.ndim != 2 or tex.size == 0:
            raise GeometryError(f"quad texture must be a non-empty 2-D array, got {tex.shape}")
        tex = np.ascontiguousarray(tex, dtype=np.float32)
        if not np.all(np.isfinite(tex)) or tex.min() < 0.0 or tex.max() > 1.0:
            raise GeometryError("quad texture albedo must be finite and within [0, 1]")
        tex.setflags(write=False)
        object.__setattr__(self, "texture", tex)
        shade = float(self.shade)
        if not np.isfinite(shade) or shade < 0.0:
            raise GeometryError(f"quad shade must be finite and >= 0, got {self.shade}")
        object.__setattr__(self, "shade", shade)
        lu, lv = np.linalg.norm(self.axis_u), np.linalg.norm(self.axis_v)
        cross = np.linalg.norm(np.cross(self.axis_u, self.axis_v))
        if lu == 0.0 or lv == 0.0 or cross < 1e-9 * lu * lv:
            raise GeometryError("quad axes must be non-zero and not parallel")
        if self.gloss is not None and not isinstance(self.gloss, Gloss):
            raise GeometryError("quad gloss must be a Gloss or None")

    @property
    def corners(self) -> NDArray[np.float64]:
        """World corners, shape (4, 3): texture top-left, top-right, bottom-right, bottom-left."""
        o, u, v = self.origin, self.axis_u, self.axis_v
        return np.stack([o, o + u, o + u + v, o + v])

    @property
    def front_normal(self) -> NDArray[np.float64]:
        """Unit normal of the front face, ``axis_v x axis_u`` normalised, shape (3,)."""
        n = np.cross(self.axis_v, self.axis_u)
        return n / np.linalg.norm(n)


def _rotation(R: ArrayLike) -> NDArray[np.float64]:
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
        raise GeometryError("R must be a 3x3 rotation matrix")
    return R


def tag_quad(
    tag_id: int,
    size_m: float,
    R: ArrayLike,
    p: ArrayLike,
    margin_cells: int = 1,
    shade: float = 1.0,
    two_sided: bool = False,
) -> Quad:
    """The printed BEEtag ``tag_id`` of side ``size_m`` at pose ``(R, p)`` (tag to world).

    The texture is ``tag_image(tag_id, margin_cells=margin_cells)``; the textured square has
    side ``size_m * (9 + 2 m) / 9`` and is centred on ``p``. By default only the printed face
    (tag-frame +z) is visible.
    """
    if not size_m > 0.0:
        raise GeometryError(f"tag size must be positive, got {size_m}")
    if margin_cells < 0:
        raise GeometryError(f"margin_cells must be >= 0, got {margin_cells}")
    R = _rotation(R)
    p = _vector(p, "tag position")
    texture = tag_image(tag_id, margin_cells=margin_cells).astype(np.float32)
    side = size_m * texture.shape[0] / TAG_CELLS
    origin = p + R @ np.array([-side / 2.0, side / 2.0, 0.0])
    return Quad(origin, side * R[:, 0], -side * R[:, 1], texture, shade, two_sided)


def box_quads(
    centre: ArrayLike,
    size: ArrayLike,
    *,
    R: ArrayLike | None = None,
    albedo: float = 0.5,
    light_dir: ArrayLike = (0.3, 0.2, 1.0),
    ambient: float = 0.35,
) -> list[Quad]:
    """The six outward-facing, one-sided faces of a box of uniform albedo.

    Parameters
    ----------
    centre : array_like, shape (3,)
        Box centre in the world (metres).
    size : array_like, shape (3,)
        Edge lengths along the box axes (metres), all positive.
    R : array_like, shape (3, 3), optional
        Box-to-world rotation (identity: axis-aligned).
    albedo : float
        Albedo of every face, in [0, 1].
    light_dir : array_like, shape (3,)
        World direction toward a distant light.
    ambient : float
        Face shade is ``ambient + (1 - ambient) * max(0, normal . light)``.

    Returns
    -------
    list of Quad
        Faces -x, +x, -y, +y, -z, +z (box frame), each with its front facing outward.
    """
    centre = _vector(centre, "box centre")
    size = np.asarray(size, dtype=float)
    if size.shape != (3,) or not np.all(size > 0.0):
        raise GeometryError(f"box size must be three positive lengths, got {size}")
    R = np.eye(3) if R is None else _rotation(R)
    light = _vector(light_dir, "light direction")
    if np.linalg.norm(light) == 0.0:
        raise GeometryError("light direction must be non-zero")
    light = light / np.linalg.norm(light)
    texture = np.full((1, 1), albedo, dtype=np.float32)
    faces = []
    for k in range(3):
        i, j = (k + 1) % 3, (k + 2) % 3
        for sign in (-1.0, 1.0):
            normal = sign * R[:, k]
            u = size[i] * R[:, i]
            v = size[j] * R[:, j]
            if np.dot(np.cross(v, u), normal) < 0.0:
                v = -v
            face_centre = centre + normal * size[k] / 2.0
            shade = ambient + (1.0 - ambient) * max(0.0, float(normal @ light))
            faces.append(Quad(face_centre - (u + v) / 2.0, u, v, texture, shade, False))
    return faces


@dataclass(frozen=True)
class _CameraGloss:
    """A :class:`Gloss` in one camera's frame: lamp position, front normal, unit axes."""

    strength: float
    shininess: float
    tan_bend: float
    lamp: NDArray[np.float64]
    normal: NDArray[np.float64]
    unit_u: NDArray[np.float64]
    unit_v: NDArray[np.float64]


@dataclass(frozen=True)
class _Prepared:
    """A quad in one camera's frame, as linear forms of the ray ``d = (x, y, 1)``.

    ``q = h[0:3] . d`` is the inverse depth ``1 / z`` of the plane hit; ``h[3:6] . d`` and
    ``h[6:9] . d`` are ``(2 a - 1) q`` and ``(2 b - 1) q`` for texture coordinates ``(a, b)``,
    so a hit in front lies on the quad iff both have magnitude ``<= q``. ``outline`` is
    the convex outline (k, 2) of its part beyond ``Z_NEAR_M`` in normalised coordinates.
    ``gloss`` is the quad's :class:`Gloss` in the camera frame, or None.
    """

    h: tuple[float, ...]
    texture: NDArray[np.float32]
    shade: float
    outline: NDArray[np.float64]
    gloss: _CameraGloss | None = None


def _clip_near(corners: NDArray[np.float64]) -> NDArray[np.float64]:
    """Clip a convex polygon (camera frame, (k, 3)) to ``z >= Z_NEAR_M``."""
    out = []
    for a, b in zip(corners, np.roll(corners, -1, axis=0), strict=True):
        a_in, b_in = a[2] >= Z_NEAR_M, b[2] >= Z_NEAR_M
        if a_in:
            out.append(a)
        if a_in != b_in:
            s = (Z_NEAR_M - a[2]) / (b[2] - a[2])
            out.append(a + s * (b - a))
    return np.array(out).reshape(-1, 3)


def _prepare(quad: Quad, camera: Camera) -> _Prepared | None:
    """Camera-frame linear forms of ``quad``; None if it cannot be seen at all.

    With ``n = u x v`` the plane is hit at depth ``z = (n . o) / (n . d)`` and
    ``a = p_a . d / (n . d)``, ``b = p_b . d / (n . d)``.
    """
    o = camera.R @ quad.origin + camera.t
    u = camera.R @ quad.axis_u
    v = camera.R @ quad.axis_v
    n = np.cross(u, v)
    n_o = float(n @ o)
    # The front normal is -n; the camera (origin) sees the front if -n . (0 - o) > 0.
    if n_o == 0.0 or (not quad.two_sided and n_o < 0.0):
        return None
    visible = _clip_near(np.stack([o, o + u, o + u + v, o + v]))
    if len(visible) == 0:
        return None
    xy = visible[:, :2] / visible[:, 2:]
    nn = float(n @ n)
    gu = np.cross(v, n) / nn
    gv = np.cross(n, u) / nn
    pa = n_o * gu - (gu @ o) * n
    pb = n_o * gv - (gv @ o) * n
    forms = np.concatenate([n, 2.0 * pa - n, 2.0 * pb - n]) / n_o
    gloss = None
    if quad.gloss is not None:
        g = quad.gloss
        gloss = _CameraGloss(g.strength, g.shininess, float(np.tan(g.bend)),
                             camera.R @ g.lamp + camera.t, camera.R @ quad.front_normal,
                             u / np.linalg.norm(u), v / np.linalg.norm(v))
    return _Prepared(tuple(forms.tolist()), quad.texture, quad.shade, xy, gloss)


def _distortion_and_jacobian(
    x: NDArray, y: NDArray, dist: NDArray
) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray, NDArray]:
    k1, k2, p1, p2, k3 = dist
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    d_radial = k1 + r2 * (2.0 * k2 + 3.0 * r2 * k3)
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    jxx = radial + 2.0 * x * x * d_radial + 2.0 * p1 * y + 6.0 * p2 * x
    jxy = 2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y
    jyy = radial + 2.0 * y * y * d_radial + 6.0 * p1 * y + 2.0 * p2 * x
    return xd, yd, jxx, jxy, jyy, jxx * jyy - jxy * jxy


def undistort_normalized(
    xd: ArrayLike, yd: ArrayLike, dist: ArrayLike, *, max_iter: int = 30
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Invert the ``(k1, k2, p1, p2, k3)`` distortion by vectorised Newton iteration.

    Parameters
    ----------
    xd, yd : array_like, same shape
        Distorted normalised coordinates.
    dist : array_like, shape (5,)

    Returns
    -------
    x, y : ndarray
        Undistorted normalised coordinates, residual below 1e-12.

    Raises
    ------
    GeometryError
        If the lens model folds over (is not invertible) at some of the points.
    """
    xd = np.asarray(xd, dtype=float)
    yd = np.asarray(yd, dtype=float)
    dist = np.asarray(dist, dtype=float)
    x, y = xd.copy(), yd.copy()
    for _ in range(max_iter):
        fx, fy, jxx, jxy, jyy, det = _distortion_and_jacobian(x, y, dist)
        rx, ry = xd - fx, yd - fy
        if max(np.abs(rx).max(initial=0.0), np.abs(ry).max(initial=0.0)) < 1e-12:
            break
        with np.errstate(divide="ignore", invalid="ignore"):
            x = x + (jyy * rx - jxy * ry) / det
            y = y + (jxx * ry - jxy * rx) / det
    fx, fy, jxx, _, jyy, det = _distortion_and_jacobian(x, y, dist)
    residual = np.maximum(np.abs(xd - fx), np.abs(yd - fy))
    # A fold (det <= 0) or a mirrored branch (negative diagonal) is not the lens.
    if not (np.all(residual < 1e-10) and np.all(det > 0.0) and np.all(np.minimum(jxx, jyy) > 0.0)):
        raise GeometryError(
            "lens distortion is not invertible over the image",
            hint="check the distortion coefficients; the model folds within the field of view",
        )
    return x, y


class _RayMap:
    """Undistorted normalised ray coordinates of a camera's supersampled pixel grid.

    Stores the distortion correction ``undistorted - distorted`` (float32) at every pixel
    centre from -1 to W (H) and interpolates it bilinearly at sub-pixel samples; the
    distorted coordinates themselves are affine in the pixel position.
    """

    def __init__(self, camera: Camera, supersample: int):
        self.width, self.height, self.S = camera.width, camera.height, supersample
        K = camera.K
        self._fx, self._fy, self._skew = K[0, 0], K[1, 1], K[0, 1]
        self._cx, self._cy = K[0, 2], K[1, 2]
        W, H = self.width, self.height
        du = np.empty((H + 2, W + 2), np.float32)
        dv = np.empty((H + 2, W + 2), np.float32)
        x_full = np.empty((H + 2, W + 2))
        y_full = np.empty((H + 2, W + 2))
        cols = np.arange(-1, W + 1, dtype=float)
        for start in range(0, H + 2, 256):
            rows = np.arange(start - 1, min(start + 256, H + 2) - 1, dtype=float)
            xd, yd = self._distorted(cols[None, :], rows[:, None])
            xd, yd = np.broadcast_arrays(xd, yd)
            x, y = undistort_normalized(xd, yd, camera.dist)
            block = slice(start, start + len(rows))
            du[block], dv[block] = x - xd, y - yd
            x_full[block], y_full[block] = x, y
        self._du, self._dv = du, dv
        self.n_tiles = (-(-H // TILE_PX), -(-W // TILE_PX))
        self.tile_bounds = np.stack([
            self._tile_reduce(x_full, np.min) - _TILE_SLACK,
            self._tile_reduce(x_full, np.max) + _TILE_SLACK,
            self._tile_reduce(y_full, np.min) - _TILE_SLACK,
            self._tile_reduce(y_full, np.max) + _TILE_SLACK,
        ])

    def _distorted(self, u: NDArray, v: NDArray) -> tuple[NDArray, NDArray]:
        yd = (v - self._cy) / self._fy
        return (u - self._cx - self._skew * yd) / self._fx, yd

    def _tile_reduce(self, values: NDArray[np.float64], reduce) -> NDArray[np.float64]:
        """Reduce ``values`` (padded grid) over each tile and its one-pixel neighbourhood."""
        nty, ntx = self.n_tiles
        by_col = np.stack(
            [reduce(values[:, j * TILE_PX: min((j + 1) * TILE_PX, self.width) + 2], axis=1)
             for j in range(ntx)], axis=1,
        )
        return np.stack(
            [reduce(by_col[i * TILE_PX: min((i + 1) * TILE_PX, self.height) + 2], axis=0)
             for i in range(nty)], axis=0,
        )

    def tiles_hit(self, outline: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Tiles (nty, ntx) whose rays may fall in a convex outline (k, 2), normalised coords.

        Conservative: a tile is dropped only if its ray bounding box lies wholly outside the
        outline's bounding box or beyond one of its edges.
        """
        xmin, xmax, ymin, ymax = self.tile_bounds
        hit = (xmax >= outline[:, 0].min()) & (xmin <= outline[:, 0].max())
        hit &= (ymax >= outline[:, 1].min()) & (ymin <= outline[:, 1].max())
        ahead = np.roll(outline, -1, axis=0)
        edges = ahead - outline
        area2 = np.sum(outline[:, 0] * ahead[:, 1] - outline[:, 1] * ahead[:, 0])
        if abs(area2) < 1e-12:
            return hit
        # Outward normals for either orientation of the outline.
        normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1) * np.sign(area2)
        for (nx, ny), point in zip(normals, outline, strict=True):
            nearest = nx * (xmin if nx > 0 else xmax) + ny * (ymin if ny > 0 else ymax)
            hit &= nearest <= nx * point[0] + ny * point[1]
        return hit

    def sample_positions(self, start: int, stop: int) -> NDArray[np.float64]:
        """Sub-sample coordinates of pixels ``start..stop-1`` along one axis, shape (n*S,)."""
        offsets = (np.arange(self.S) + 0.5) / self.S - 0.5
        return (np.arange(start, stop, dtype=float)[:, None] + offsets).ravel()

    def rays(
        self, r0: int, r1: int, c0: int, c1: int, dtype: type = np.float32
    ) -> tuple[NDArray, NDArray]:
        """Undistorted normalised (x, y) of the samples of pixel rows r0..r1-1, cols c0..c1-1.

        Returns two arrays of shape ((r1 - r0) S, (c1 - c0) S). The small distortion
        correction is interpolated in float32, added to the distorted coordinates in
        float64 and the sum rounded once to ``dtype``.
        """
        S = self.S
        su = self.sample_positions(c0, c1)
        i0 = np.floor(su).astype(np.intp) + 1
        fu = (su + 1.0 - i0).astype(np.float32)
        # Row sub-sample k of every pixel row interpolates map rows (start_k + r, start_k + r + 1).
        offsets = self.sample_positions(0, 1)
        starts = np.floor(offsets).astype(np.intp) + 1
        fv = (offsets + 1.0 - starts).astype(np.float32)
        sv = self.sample_positions(r0, r1)
        yd = (sv - self._cy) / self._fy
        xd_u = (su - self._cx) / self._fx
        xd_v = -self._skew / self._fx * yd
        h = r1 - r0
        out = []
        for grid, base_u, base_v in ((self._du, xd_u, xd_v), (self._dv, 0.0, yd)):
            block = grid[r0: r1 + 2]
            along_u = block[:, i0] * (1.0 - fu) + block[:, i0 + 1] * fu
            fine = np.empty((h, S, along_u.shape[1]), np.float32)
            for k in range(S):
                lo = along_u[starts[k]: starts[k] + h]
                hi = along_u[starts[k] + 1: starts[k] + 1 + h]
                np.multiply(lo, 1.0 - fv[k], out=fine[:, k])
                fine[:, k] += hi * fv[k]
            total = np.add(fine.reshape(h * S, -1), base_u, dtype=float)
            total += np.reshape(base_v, (-1, 1))
            out.append(total.astype(dtype))
        return out[0], out[1]


class _Scratch:
    """Reusable work arrays for compositing into a band of samples."""

    def __init__(self, shape: tuple[int, int]):
        self.f = [np.empty(shape, np.float32) for _ in range(5)]
        self.b = [np.empty(shape, np.bool_) for _ in range(2)]


def _composite(
    quad: _Prepared,
    sl: tuple[slice, slice],
    x: NDArray[np.float32],
    y: NDArray[np.float32],
    inv_depth: NDArray[np.float32],
    colour: NDArray[np.float32],
    scratch: _Scratch,
) -> None:
    """Z-buffer ``quad`` into ``inv_depth`` and ``colour`` (in place) over samples ``sl``.

    ``inv_depth`` holds ``1 / z`` of the nearest hit so far (0: none), so nearer is larger
    and hits behind the camera (``q <= 0``) never win.
    """
    x, y, inv_depth, colour = x[sl], y[sl], inv_depth[sl], colour[sl]
    q, ta, tb, t1, t2 = (f[sl] for f in scratch.f)
    inside, nearer = (b[sl] for b in scratch.b)
    h = quad.h
    for out, (cx, cy, c1) in zip((q, ta, tb), (h[0:3], h[3:6], h[6:9]), strict=True):
        np.multiply(x, cx, out=out)
        np.multiply(y, cy, out=t1)
        out += t1
        out += c1
    np.abs(ta, out=t1)
    np.abs(tb, out=t2)
    np.maximum(t1, t2, out=t1)
    np.less_equal(t1, q, out=inside)
    inside &= np.greater(q, inv_depth, out=nearer)
    np.copyto(inv_depth, q, where=inside)
    tex = quad.texture
    if tex.size == 1 and quad.gloss is None:
        np.copyto(colour, np.float32(tex[0, 0] * quad.shade), where=inside)
        return
    rows, cols = tex.shape
    q_in = q[inside]
    sa, sb = ta[inside] / q_in, tb[inside] / q_in
    i = ((sb + 1.0) * (rows / 2.0)).astype(np.intp)
    j = ((sa + 1.0) * (cols / 2.0)).astype(np.intp)
    value = tex[np.minimum(i, rows - 1), np.minimum(j, cols - 1)] * np.float32(quad.shade)
    if quad.gloss is not None:
        value += _highlight(quad.gloss, x[inside], y[inside], q_in, sa, sb)
    colour[inside] = value


def _highlight(
    gloss: _CameraGloss,
    x: NDArray[np.float32],
    y: NDArray[np.float32],
    q: NDArray[np.float32],
    sa: NDArray[np.float32],
    sb: NDArray[np.float32],
) -> NDArray[np.float32]:
    """Blinn-Phong radiance (N,) at hits of rays ``(x, y, 1)`` with inverse depth ``q``.

    ``sa, sb`` are the texture coordinates ``2 a - 1, 2 b - 1`` in [-1, 1], along which
    the normal tilts (``Gloss.bend``).
    """
    point = np.stack([x, y, np.ones_like(x)]) / q  # (3, N), camera frame
    normal = gloss.normal[:, None] + gloss.tan_bend * (
        gloss.unit_u[:, None] * sa + gloss.unit_v[:, None] * sb)
    normal /= np.linalg.norm(normal, axis=0)
    view = -point / np.linalg.norm(point, axis=0)
    light = gloss.lamp[:, None] - point
    light /= np.linalg.norm(light, axis=0)
    half = view + light
    half /= np.linalg.norm(half, axis=0)
    cos_h = np.sum(normal * half, axis=0)
    lit = (np.sum(normal * light, axis=0) > 0.0) & (np.sum(normal * view, axis=0) > 0.0)
    return np.where(lit, gloss.strength * np.maximum(cos_h, 0.0) ** gloss.shininess,
                    0.0).astype(np.float32)


class Renderer:
    """Renders one camera's view of a static scene plus moving quads.

    Parameters
    ----------
    camera : Camera
    static_quads : sequence of Quad
        The scene that never moves; rendered once here (full frame, supersampled).
    supersample : int
        Samples per pixel along each axis (box filter over ``supersample**2`` samples).
    ambient_background : float
        Radiance of rays that hit no quad.
    """

    def __init__(
        self,
        camera: Camera,
        static_quads: Sequence[Quad],
        *,
        supersample: int = 4,
        ambient_background: float = 0.0,
    ):
        if int(supersample) != supersample or supersample < 1:
            raise InputError(f"supersample must be a positive integer, got {supersample}")
        if not all(isinstance(q, Quad) for q in static_quads):
            raise InputError("static_quads must all be Quad instances")
        self.camera = camera
        self.supersample = int(supersample)
        self.background = float(ambient_background)
        self.static_quads = tuple(static_quads)
        self._rays = _RayMap(camera, self.supersample)
        self._static = [
            (p, self._rays.tiles_hit(p.outline))
            for p in (_prepare(q, camera) for q in self.static_quads)
            if p is not None
        ]
        self._cache: OrderedDict[tuple[int, int], tuple[NDArray, NDArray]] = OrderedDict()
        self._cache_tiles = max(1, _CACHE_BYTES // (8 * (TILE_PX * self.supersample) ** 2))
        nty, ntx = self._rays.n_tiles
        self._static_image = self._render_tiles(0, nty, 0, ntx, [], cache=False)
        self._static_image.setflags(write=False)

    @property
    def static_image(self) -> NDArray[np.float32]:
        """Radiance of the static scene alone, shape (H, W), read-only."""
        return self._static_image

    def render(self, dynamic: Sequence[Sequence[Quad]]) -> NDArray[np.float32]:
        """Radiance (H, W) float32 with moving quads, averaged over the shutter samples.

        Parameters
        ----------
        dynamic : sequence of sequence of Quad
            ``dynamic[k]`` are the moving quads at shutter sample ``k``. Empty: the static
            image.
        """
        prepared = []
        for quads in dynamic:
            if not all(isinstance(q, Quad) for q in quads):
                raise InputError("dynamic quads must all be Quad instances")
            visible = [p for p in (_prepare(q, self.camera) for q in quads) if p is not None]
            prepared.append([(p, self._rays.tiles_hit(p.outline)) for p in visible])
        image = self._static_image.copy()
        hit = [tiles for sample in prepared for _, tiles in sample]
        if not hit:
            return image
        labels, _ = ndimage.label(np.logical_or.reduce(hit), structure=np.ones((3, 3)))
        for rows, cols in ndimage.find_objects(labels):
            r0, c0 = rows.start * TILE_PX, cols.start * TILE_PX
            patch = self._render_tiles(rows.start, rows.stop, cols.start, cols.stop, prepared)
            image[r0: r0 + patch.shape[0], c0: c0 + patch.shape[1]] = patch
        return image

    def _render_tiles(
        self,
        ty0: int,
        ty1: int,
        tx0: int,
        tx1: int,
        dynamic: list[list[tuple[_Prepared, NDArray[np.bool_]]]],
        *,
        cache: bool = True,
    ) -> NDArray[np.float32]:
        """Radiance of tile rows ty0..ty1-1, cols tx0..tx1-1, in bands bounded in memory.

        The static layer's samples come from (and go to) the tile cache if ``cache``.
        """
        S = self.supersample
        c0, c1 = tx0 * TILE_PX, min(tx1 * TILE_PX, self.camera.width)
        band = max(1, _BAND_SAMPLES // ((c1 - c0) * S * S * TILE_PX))
        out = []
        for by0 in range(ty0, ty1, band):
            by1 = min(by0 + band, ty1)
            r0, r1 = by0 * TILE_PX, min(by1 * TILE_PX, self.camera.height)
            x, y = self._rays.rays(r0, r1, c0, c1)
            scratch = _Scratch(x.shape)
            inv_depth, colour = self._static_samples(by0, by1, tx0, tx1, x, y, scratch, cache)
            if dynamic:
                tiles = (slice(by0, by1), slice(tx0, tx1))
                total = np.zeros_like(colour)
                for sample in dynamic:
                    active = [(q, hit[tiles]) for q, hit in sample if hit[tiles].any()]
                    if not active:
                        total += colour
                        continue
                    d, c = inv_depth.copy(), colour.copy()
                    for quad, hit in active:
                        self._composite_hit(quad, hit, (0, 0), x, y, d, c, scratch)
                    total += c
                colour = total / np.float32(len(dynamic))
            h, w = r1 - r0, c1 - c0
            out.append(colour.reshape(h, S, w, S).mean(axis=(1, 3), dtype=np.float32))
        return np.concatenate(out, axis=0)

    def _static_samples(
        self,
        ty0: int,
        ty1: int,
        tx0: int,
        tx1: int,
        x: NDArray[np.float32],
        y: NDArray[np.float32],
        scratch: _Scratch,
        cache: bool,
    ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Per-sample inverse depth and colour of the static scene over a band of tiles."""
        step = TILE_PX * self.supersample
        inv_depth = np.zeros(x.shape, np.float32)
        colour = np.full(x.shape, self.background, np.float32)
        keys = [(i, j) for i in range(ty0, ty1) for j in range(tx0, tx1)]
        missing = [key for key in keys if key not in self._cache] if cache else keys
        if missing:
            rows = [i for i, _ in missing]
            cols = [j for _, j in missing]
            m0, m1, n0, n1 = min(rows), max(rows) + 1, min(cols), max(cols) + 1
            offset = (m0 - ty0, n0 - tx0)
            for quad, hit in self._static:
                sub = hit[m0:m1, n0:n1]
                self._composite_hit(quad, sub, offset, x, y, inv_depth, colour, scratch)
        else:
            m0 = m1 = n0 = n1 = 0
        if not cache:
            return inv_depth, colour
        for i, j in keys:
            sl = (slice((i - ty0) * step, (i - ty0 + 1) * step),
                  slice((j - tx0) * step, (j - tx0 + 1) * step))
            if m0 <= i < m1 and n0 <= j < n1:
                self._cache[i, j] = (inv_depth[sl].copy(), colour[sl].copy())
            else:
                inv_depth[sl], colour[sl] = self._cache[i, j]
                self._cache.move_to_end((i, j))
        while len(self._cache) > self._cache_tiles:
            self._cache.popitem(last=False)
        return inv_depth, colour

    def _composite_hit(
        self,
        quad: _Prepared,
        hit: NDArray[np.bool_],
        offset: tuple[int, int],
        x: NDArray[np.float32],
        y: NDArray[np.float32],
        inv_depth: NDArray[np.float32],
        colour: NDArray[np.float32],
        scratch: _Scratch,
    ) -> None:
        """Composite ``quad`` over the span of its ``hit`` tiles in each tile row.

        ``hit`` covers tiles from ``offset`` (tile rows, cols) within the sample arrays.
        """
        step = TILE_PX * self.supersample
        for row in np.flatnonzero(hit.any(axis=1)):
            cols = np.flatnonzero(hit[row])
            r0 = (offset[0] + row) * step
            c0, c1 = (offset[1] + cols[0]) * step, (offset[1] + cols[-1] + 1) * step
            sl = (slice(r0, r0 + step), slice(c0, c1))
            _composite(quad, sl, x, y, inv_depth, colour, scratch)

    def occluded(
        self,
        points_world: ArrayLike,
        ignore: Collection[Quad] = (),
        extra: Sequence[Quad] = (),
        *,
        tolerance_m: float = 1e-6,
    ) -> NDArray[np.bool_]:
        """Whether the segment from the camera centre to each point is blocked.

        Parameters
        ----------
        points_world : array_like, shape (N, 3)
        ignore : collection of Quad
            Static quads not to test (by identity), e.g. the surface a point lies on.
        extra : sequence of Quad
            Further occluders, e.g. the moving body at this instant.
        tolerance_m : float
            Hits closer than this to the point (along the segment, metres) do not count.

        Returns
        -------
        ndarray of bool, shape (N,)
            One-sided quads block only when the camera sees their front, as in the render.
        """
        points = np.asarray(points_world, dtype=float)
        if points.ndim != 2 or points.shape[1] != 3:
            raise GeometryError(f"points must have shape (N, 3), got {points.shape}")
        ignored = {id(q) for q in ignore}
        centre = self.camera.centre
        seg = points - centre
        length = np.linalg.norm(seg, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            limit = 1.0 - tolerance_m / length
        blocked = np.zeros(len(points), bool)
        for quad in [*(q for q in self.static_quads if id(q) not in ignored), *extra]:
            n = np.cross(quad.axis_u, quad.axis_v)
            to_origin = quad.origin - centre
            if not quad.two_sided and n @ to_origin < 0.0:
                continue
            nn = n @ n
            with np.errstate(divide="ignore", invalid="ignore"):
                lam = (n @ to_origin) / (seg @ n)
                rel = lam[:, None] * seg - to_origin
                a = rel @ (np.cross(quad.axis_v, n) / nn)
                b = rel @ (np.cross(n, quad.axis_u) / nn)
                blocked |= (lam > 0.0) & (lam < limit) & (a >= 0) & (a < 1) & (b >= 0) & (b < 1)
        return blocked


def vignetting_field(width: int, height: int, vignetting: float) -> NDArray[np.float64]:
    """Smooth cos^4 falloff, 1 at the image centre and ``1 - vignetting`` at the corners.

    ``(1 + (r / F)^2)^-2`` with ``r`` the distance from the centre in pixels and ``F`` chosen
    to meet the corner value. Shape (height, width).
    """
    if not 0.0 <= vignetting < 1.0:
        raise InputError(f"vignetting must be in [0, 1), got {vignetting}")
    v, u = np.mgrid[0:height, 0:width]
    r2 = (u - (width - 1) / 2.0) ** 2 + (v - (height - 1) / 2.0) ** 2
    corner2 = ((width - 1) / 2.0) ** 2 + ((height - 1) / 2.0) ** 2
    k = ((1.0 - vignetting) ** -0.5 - 1.0) / max(corner2, 1.0)
    return (1.0 + k * r2) ** -2


def finish(
    radiance: ArrayLike,
    *,
    rng: np.random.Generator,
    noise_sigma: float = 0.0,
    vignetting: float = 0.0,
    gain: float = 1.0,
    lighting_gradient: ArrayLike | None = None,
    bit_depth: int = 8,
    blur_sigma: float = 0.0,
) -> NDArray[np.unsignedinteger]:
    """Grey levels a camera records for a radiance image.

    Parameters
    ----------
    radiance : array_like, shape (H, W)
        Radiance, 1 = full scale (highlights may exceed it: the sensor clips them).
    rng : numpy.random.Generator
        Source of the sensor noise.
    noise_sigma : float
        Standard deviation of additive Gaussian noise, in 8-bit grey levels.
    vignetting : float
        Fractional darkening at the image corners (:func:`vignetting_field`).
    gain : float
        Multiplier on the radiance.
    lighting_gradient : array_like, broadcastable to (H, W), optional
        Smooth multiplicative field (uneven light).
    bit_depth : int
        1 to 16; uint8 output up to 8 bits, uint16 above.
    blur_sigma : float
        Defocus: standard deviation (px) of a Gaussian blur of the radiance, before it
        is recorded (so a blurred highlight still saturates), >= 0.

    Returns
    -------
    ndarray, shape (H, W)
        ``round(clip(blur(radiance) * gain * field * vignetting * (2^bits - 1) + noise))``.
    """
    image = np.asarray(radiance, dtype=float)
    if image.ndim != 2:
        raise InputError(f"radiance must be a 2-D image, got shape {image.shape}")
    if not 1 <= bit_depth <= 16:
        raise InputError(f"bit_depth must be in 1..16, got {bit_depth}")
    if noise_sigma < 0.0:
        raise InputError(f"noise_sigma must be >= 0, got {noise_sigma}")
    if not (np.isfinite(blur_sigma) and blur_sigma >= 0.0):
        raise InputError(f"blur_sigma must be finite and >= 0, got {blur_sigma}")
    levels = 2**bit_depth - 1
    if blur_sigma:
        image = ndimage.gaussian_filter(image, blur_sigma, mode="nearest")
    image = image * (gain * levels)
    if lighting_gradient is not None:
        field = np.asarray(lighting_gradient, dtype=float)
        try:
            image = image * np.broadcast_to(field, image.shape)
        except ValueError:
            raise InputError(
                f"lighting_gradient of shape {field.shape} does not fit an image of {image.shape}"
            ) from None
    if vignetting:
        image *= vignetting_field(image.shape[1], image.shape[0], vignetting)
    if noise_sigma:
        image += rng.normal(0.0, noise_sigma * levels / 255.0, image.shape)
    dtype = np.uint8 if bit_depth <= 8 else np.uint16
    return np.clip(np.rint(image), 0, levels).astype(dtype)
