"""Ray casting of planar scenes: nearest surface per pixel, exact inverse depth, filtered texturing.

For a plane with unit normal n through o, seen by a camera at c with rotation R (camera to world)
and intrinsics K, the ray of pixel (x, y) is z * R K^-1 [x, y, 1]. With h = n.(o - c) and
n_c = R^T n, its inverse depth is

    w(x, y) = n_c . K^-1 [x, y, 1] / h,

affine in (x, y); so are w times the in-plane coordinates (a texture coordinate s is
((c - o).u) w + (R^T u) . K^-1 [x, y, 1], scaled to texels). A view is therefore three affine
functions per plane (``ViewGeometry.coef``) and ray casting is a depth test over them: the
surface with the largest w > 0 whose (s, t) lie inside the rectangle (and on the kept side of its
cuts: p s + q t + r >= 0 is p (w s) + q (w t) + r w >= 0, linear in the same numerators) wins. Disparity is
fx * baseline * w, exactly.

Texturing samples a mip-mapped atlas (``textures.texture_atlas``) trilinearly, the level chosen
from the exact Jacobian of the pixel-to-texel map so that both views are filtered to the same
band limit and warping one into the other with the true disparity reproduces it (the photometric
check of the tests). Pixels where the visible surface changes (with visible contrast) are
box-filtered: 8 depth samples give each surface's coverage of the pixel and each surface is shaded
once at the centroid of its samples, so creases and silhouettes are anti-aliased too. Depth,
disparity and the visible plane stay point samples at pixel centres.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mipstereo.data.sequence import Calibration
from mipstereo.data.synthetic.depth_test import Z_NEAR_M, box_tasks, depth_test, point_tasks
from mipstereo.data.synthetic.scene import Scene
from mipstereo.data.synthetic.textures import TextureAtlas

__all__ = ["Z_NEAR_M", "ViewGeometry", "view_geometry", "cast_grid", "cast_points", "surface_at", "shade",
           "render_view", "RenderedView", "SurfaceBuffer", "Surfaces"]

LOD_BIAS = 0.5  # extra blur (in mip levels): keeps texture content below ~0.35 cycles/px
# Sub-pixel sample offsets (px) where the visible surface changes: "n-rooks" patterns have one
# sample per row and column, which resolves near-horizontal and near-vertical edges as finely as
# an n x n grid would with n instead of n**2 samples.
AA_PATTERN = (np.array([[0, 3], [1, 6], [2, 1], [3, 4], [4, 7], [5, 2], [6, 5], [7, 0]], np.float32)
              + 0.5) / 8 - 0.5
AA_CONTRAST = 4.0  # grey levels: surface changes with less contrast than this are not anti-aliased
_REMAP_ROW = 1024  # cv2.remap needs sides below 32767: point lists are wrapped into rows of this length


@dataclass(frozen=True)
class ViewGeometry:
    """The scene's planes as affine functions of the pixel coordinates of one view.

    Attributes:
        coef: float32 [P + 1, 3, 3]; row 0 of plane p gives inverse depth w (1/m), rows 1 and 2 give
            w * s and w * t (s, t texels from the rectangle's corner), each as coefficients of
            (x, y, 1) in pixels. The extra last entry is all zero: "no surface", for index -1.
        footprint: float32 [P + 1, 2, 4] coefficients of the texel footprint (``_footprint_coefficients``).
        extent: float32 [P, 2] rectangle size in texels along u and v.
        cut: float32 [P + 1, MAX_CUTS, 3] cuts of each plane as coefficients of (s, t, 1) texels.
        has_cut: bool [P + 1] whether a plane has any cut (the others skip the test).
        candidates: int [Q] planes that may be visible (in front of the camera, inside the frustum,
            facing it), nearest first.
        boxes: int [Q, 4] (y0, y1, x0, x1) pixel bounding box (exclusive ends) of each candidate.
        w_max: float32 [Q] the largest inverse depth (1/m) of each candidate in view.
        R, c: the camera's rotation (camera to world) [3, 3] and centre [3] m.
        calib: the intrinsics and image size.
    """

    coef: np.ndarray
    footprint: np.ndarray
    extent: np.ndarray
    cut: np.ndarray
    has_cut: np.ndarray
    candidates: np.ndarray
    boxes: np.ndarray
    w_max: np.ndarray
    R: np.ndarray
    c: np.ndarray
    calib: Calibration


def _screen_boxes(corners_cam: np.ndarray, calib: Calibration) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel bounding boxes of rectangles [P, 4, 3] (camera frame) clipped to z >= Z_NEAR_M.

    The clipped polygon's vertices are the corners in front of the near plane and the points where
    edges cross it (Sutherland-Hodgman, vectorised over planes). Returns whether anything is left
    in the image [P] bool, boxes (y0, y1, x0, x1) [P, 4] int (exclusive ends, a pixel of margin)
    and the largest inverse depth of each clipped polygon [P] (1/m; w is affine, so its maximum
    is at a vertex).
    """
    a = corners_cam
    b = np.roll(corners_cam, -1, axis=1)  # edge k runs from corner k to corner k + 1
    a_in, b_in = a[..., 2] >= Z_NEAR_M, b[..., 2] >= Z_NEAR_M
    with np.errstate(divide="ignore", invalid="ignore"):
        crossing = a + ((Z_NEAR_M - a[..., 2]) / (b[..., 2] - a[..., 2]))[..., None] * (b - a)
    points = np.concatenate([a, crossing], axis=1)  # [P, 8, 3]
    keep = np.concatenate([a_in, a_in != b_in], axis=1)
    z = np.where(keep, points[..., 2], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = calib.fx * points[..., 0] / points[..., 2] + calib.cx
        y = calib.fy * points[..., 1] / points[..., 2] + calib.cy
    x_lo = np.floor(np.where(keep, x, np.inf).min(axis=1)) - 1
    x_hi = np.ceil(np.where(keep, x, -np.inf).max(axis=1)) + 2
    y_lo = np.floor(np.where(keep, y, np.inf).min(axis=1)) - 1
    y_hi = np.ceil(np.where(keep, y, -np.inf).max(axis=1)) + 2
    boxes = np.stack([np.clip(y_lo, 0, calib.height), np.clip(y_hi, 0, calib.height),
                      np.clip(x_lo, 0, calib.width), np.clip(x_hi, 0, calib.width)], axis=1)
    boxes = np.nan_to_num(boxes, nan=0.0).astype(np.int64)  # NaN: nothing in front (invalid below)
    valid = keep.any(axis=1) & (boxes[:, 0] < boxes[:, 1]) & (boxes[:, 2] < boxes[:, 3])
    return valid, boxes, (1.0 / z.min(axis=1)).astype(np.float32)


def _in_frustum(corners_cam: np.ndarray, calib: Calibration) -> np.ndarray:
    """[P] bool: False for rectangles [P, 4, 3] (camera frame) wholly outside one side of the view
    cone (behind the near plane, or beyond the left, right, top or bottom image edge)."""
    x, y, z = corners_cam[..., 0], corners_cam[..., 1], corners_cam[..., 2]
    left = (-0.5 - calib.cx) / calib.fx
    right = (calib.width - 0.5 - calib.cx) / calib.fx
    top = (-0.5 - calib.cy) / calib.fy
    bottom = (calib.height - 0.5 - calib.cy) / calib.fy
    outside = ((z < Z_NEAR_M).all(1) | (x < left * z).all(1) | (x > right * z).all(1)
               | (y < top * z).all(1) | (y > bottom * z).all(1))
    return ~outside


def view_geometry(scene: Scene, calib: Calibration, R: np.ndarray, c: np.ndarray) -> ViewGeometry:
    """Per-plane affine coefficients and bounding boxes for a camera (R camera to world [3, 3], c [3] m)."""
    arr = scene.arrays
    R = np.asarray(R, np.float64)
    c = np.asarray(c, np.float64)
    k_inv = np.linalg.inv(calib.K)
    h = np.einsum("pi,pi->p", arr["normal"], arr["origin"] - c)
    # A plane through the camera centre is seen edge-on, a one-sided plane from behind not at all
    # (h < 0: the camera is on the normal's side).
    seen = (np.abs(h) > 1e-9) & (arr["side"] * h <= 0)
    h_safe = np.where(seen, h, 1.0)
    w_d = (arr["normal"] @ R) / h_safe[:, None]
    rel = c - arr["origin"]
    dens = arr["texels_per_m"][:, None]
    s_d = dens * (np.einsum("pi,pi->p", rel, arr["u"])[:, None] * w_d + arr["u"] @ R)
    t_d = dens * (np.einsum("pi,pi->p", rel, arr["v"])[:, None] * w_d + arr["v"] @ R)
    coef = np.zeros((len(scene) + 1, 3, 3), np.float64)
    coef[:-1] = np.stack([w_d, s_d, t_d], axis=1) @ k_inv
    corners_cam = (arr["corners"] - c) @ R  # [P, 4, 3]
    valid, boxes, w_max = _screen_boxes(corners_cam, calib)
    candidates = np.flatnonzero(seen & _in_frustum(corners_cam, calib) & valid)
    # Front to back: where a nearer plane is already drawn, a hidden one fails its first comparison.
    candidates = candidates[np.argsort(-w_max[candidates], kind="stable")]
    extent = (arr["size_m"] * arr["texels_per_m"][:, None]).astype(np.float32)
    cut = np.concatenate([arr["cut"], np.tile([0.0, 0.0, 1.0], (1, arr["cut"].shape[1], 1))]).astype(np.float32)
    has_cut = np.any(cut[:, :, :2] != 0.0, axis=(1, 2))
    return ViewGeometry(coef.astype(np.float32), _footprint_coefficients(coef), extent, cut, has_cut,
                        candidates, boxes[candidates], w_max[candidates], R, c, calib)


@dataclass
class SurfaceBuffer:
    """What the depth test keeps of the nearest surface at each sample (deferred shading).

    Attributes:
        w: inverse depth (1/m), 0 where nothing is hit.
        plane: plane index, -1 where nothing is hit.
        s, t: w times the texture coordinates (texels); divide by w to get them.
        footprint: w**4 times the squared texel footprint of a pixel step (the larger of the
            Jacobian's two columns), so log2 of the footprint is 0.5 * log2(footprint) - 2 log2(w).
    """

    w: np.ndarray
    plane: np.ndarray
    s: np.ndarray
    t: np.ndarray
    footprint: np.ndarray

    @classmethod
    def empty(cls, shape: tuple[int, ...]) -> SurfaceBuffer:
        zeros = [np.zeros(shape, np.float32) for _ in range(3)]
        return cls(np.zeros(shape, np.float32), np.full(shape, -1, np.int32), *zeros)

    def region(self, index: tuple[slice, ...]) -> SurfaceBuffer:
        return SurfaceBuffer(self.w[index], self.plane[index], self.s[index], self.t[index],
                             self.footprint[index])


def _footprint_coefficients(coef: np.ndarray) -> np.ndarray:
    """[P + 1, 2, 4]: for plane p and texture axis a, (alpha, beta, delta) such that w**2 times the
    Jacobian of the texture coordinate is (alpha y + beta) along x and (delta - alpha x) along y.

    For s = S/w with S, w affine in (x, y), ds/dx * w**2 = S_x w - S w_x is affine in y alone and
    ds/dy * w**2 is affine in x alone; the last column is unused padding.
    """
    c = coef.astype(np.float64)
    wx, wy, w0 = c[:, 0, 0:1], c[:, 0, 1:2], c[:, 0, 2:3]
    sx, sy, s0 = c[:, 1:, 0], c[:, 1:, 1], c[:, 1:, 2]
    alpha = sx * wy - wx * sy
    beta = sx * w0 - wx * s0
    delta = sy * w0 - wy * s0
    return np.stack([alpha, beta, delta, np.zeros_like(alpha)], axis=-1).astype(np.float32)


def cast_grid(geom: ViewGeometry) -> SurfaceBuffer:
    """Nearest surface at every pixel centre [H, W] (see :class:`SurfaceBuffer`): each candidate plane
    is depth-tested on its screen box."""
    best = SurfaceBuffer.empty((geom.calib.height, geom.calib.width))
    _run(geom, box_tasks(geom.candidates, geom.boxes), best)
    return best


def _run(geom: ViewGeometry, tasks: np.ndarray, best: SurfaceBuffer, x: np.ndarray | None = None,
         y: np.ndarray | None = None) -> None:
    """``depth_test`` of ``tasks`` into ``best``: at pixel centres, or at samples x, y (its shape) px."""
    grid = x is None
    x = np.zeros((1, 1), np.float32) if grid else x
    y = np.zeros((1, 1), np.float32) if grid else y
    depth_test(geom.coef, geom.footprint, geom.extent, geom.cut, geom.has_cut, tasks, grid, x, y,
               best.w, best.plane, best.s, best.t, best.footprint)


def _columns(planes: np.ndarray) -> list[tuple[np.ndarray, int]]:
    """Each column of ``planes`` [K, C] with the number of leading rows that hold all its valid
    (>= 0) entries: with rows ordered by their number of surfaces, the others are skipped."""
    out = []
    for column in planes.T:
        valid = np.flatnonzero(column >= 0)
        if len(valid):
            out.append((column, int(valid[-1]) + 1))
    return out


def cast_points(geom: ViewGeometry, x: np.ndarray, y: np.ndarray, planes: np.ndarray | None = None
                ) -> SurfaceBuffer:
    """Nearest surface at arbitrary pixel positions x, y [S, K] px (S samples of K points each).

    ``planes`` [K, C] (optional) limits the planes tested at the samples of point k to
    ``planes[k]`` (-1 = none); by default every candidate plane of the view is tested.
    """
    x, y = (np.ascontiguousarray(v, np.float32) for v in np.broadcast_arrays(x, y))
    if x.ndim != 2:
        raise ValueError(f"sample positions must be [S, K], got shape {x.shape}")
    n_samples, n_points = x.shape
    if planes is None:  # every candidate at every sample: one task per plane over the whole buffer
        blocks = np.tile(np.array([0, n_samples, 0, n_points]), (len(geom.candidates), 1))
        tasks = box_tasks(geom.candidates, blocks)
    else:
        planes = np.asarray(planes)
        if planes.ndim != 2 or planes.shape[0] != n_points:
            raise ValueError(f"planes must be [K={n_points}, C], got shape {planes.shape}")
        tasks = point_tasks(planes, n_samples)
    best = SurfaceBuffer.empty(x.shape)
    _run(geom, tasks, best, x, y)
    return best


def surface_at(geom: ViewGeometry, planes: np.ndarray, x: np.ndarray, y: np.ndarray) -> SurfaceBuffer:
    """Plane ``planes[k]`` evaluated at pixel position (x[k], y[k]) [K], whether or not it is hit
    there (the formulas of ``depth_test``, without the test)."""
    coef = np.moveaxis(geom.coef[planes], 0, -1)  # [3, 3, K]
    foot = np.moveaxis(geom.footprint[planes], 0, -1)
    w, s, t = ((c[0] * x + c[2]) + c[1] * y for c in coef)
    along_x = (foot[0, 0] * y + foot[0, 1]) ** 2 + (foot[1, 0] * y + foot[1, 1]) ** 2
    along_y = (foot[0, 2] - foot[0, 0] * x) ** 2 + (foot[1, 2] - foot[1, 0] * x) ** 2
    return SurfaceBuffer(w, np.where(w > 0, planes, -1).astype(np.int32), s, t, np.maximum(along_x, along_y))


def _remap(image: np.ndarray, map_x: np.ndarray, map_y: np.ndarray) -> np.ndarray:
    """Bilinear lookup of ``image`` at (map_x, map_y) px, maps of any one shape [...]: [..., C].

    OpenCV limits each side of a map to 32767, so long point lists are wrapped into rows.
    """
    shape = map_x.shape
    if len(shape) == 2 and max(shape) < 32767:
        return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    n = map_x.size
    rows = -(-n // _REMAP_ROW)
    flat = np.zeros((2, rows * _REMAP_ROW), np.float32)
    flat[0, :n], flat[1, :n] = map_x.ravel(), map_y.ravel()
    out = cv2.remap(image, flat[0].reshape(rows, _REMAP_ROW), flat[1].reshape(rows, _REMAP_ROW),
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(rows * _REMAP_ROW, -1)[:n].reshape(*shape, -1)


@dataclass(frozen=True)
class Surfaces:
    """Per-plane shading attributes, with a last entry for "no surface" (the sky).

    Attributes:
        offset_s, offset_t: float32 [P + 1] texture offsets (texels) along u and v.
        gain: float32 [P + 1, 3] RGB gains.
        atlas_y: float32 [P + 1] atlas y of texel (0, 0) of the plane's texture minus half a texel
            (remap addresses texel centres); the same at every level.
        level_x: float32 [n_levels] atlas x of texel (0, 0) of each level minus half a texel.
    """

    offset_s: np.ndarray
    offset_t: np.ndarray
    gain: np.ndarray
    atlas_y: np.ndarray
    level_x: np.ndarray

    @classmethod
    def of(cls, scene: Scene, atlas: TextureAtlas) -> Surfaces:
        arr = scene.arrays
        texture = np.array([atlas.index(p.texture) for p in scene.planes] + [0], np.int64)
        offset = np.concatenate([arr["offset_texels"], np.zeros((1, 2))]).astype(np.float32)
        gain = np.concatenate([arr["gain"], np.zeros((1, 3), np.float32)])
        return cls(np.ascontiguousarray(offset[:, 0]), np.ascontiguousarray(offset[:, 1]), gain,
                   atlas.texture_y[texture] - np.float32(0.5), atlas.level_x - np.float32(0.5))


def _sky(geom: ViewGeometry, scene: Scene, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Sky colour [..., 3] float32 by the elevation of the world ray through (x, y)."""
    calib = geom.calib
    d = np.stack([(x - calib.cx) / calib.fx, (y - calib.cy) / calib.fy, np.ones_like(x)], axis=-1)
    d_world = d @ geom.R.T.astype(np.float32)
    elevation = -d_world[..., 1] / np.linalg.norm(d_world, axis=-1)  # y is down
    mix = np.sqrt(np.clip(elevation, 0.0, 1.0))[..., None]
    zenith = np.asarray(scene.sky_zenith, np.float32)
    horizon = np.asarray(scene.sky_horizon, np.float32)
    return horizon + mix * (zenith - horizon)


def shade(geom: ViewGeometry, scene: Scene, atlas: TextureAtlas, surfaces: Surfaces, x: np.ndarray,
          y: np.ndarray, buf: SurfaceBuffer) -> np.ndarray:
    """Colour of the surfaces in ``buf`` seen at pixel positions x, y (its shape, px) [..., 3] float32.

    Trilinear mip-mapping: the level is log2 of the larger texel footprint of a pixel step (the
    Jacobian of the pixel-to-texel homography) plus ``LOD_BIAS``; values are 0..255.
    """
    hit = buf.plane >= 0
    index = np.where(hit, buf.plane, np.int32(len(scene)))
    inv_w = 1.0 / np.where(hit, buf.w, np.float32(1.0))
    period = np.float32(atlas.size)
    coords = []
    for numerator, offset in ((buf.s, surfaces.offset_s), (buf.t, surfaces.offset_t)):
        coord = numerator * inv_w
        coord += np.take(offset, index)
        coord -= np.floor(coord * (1.0 / period)) * period  # wrap into [0, size): textures tile
        coords.append(coord)
    top = atlas.n_levels - 1
    level = np.log2(np.maximum(buf.footprint, np.float32(1e-30)))
    level += np.log2(inv_w) * np.float32(4.0)
    level *= np.float32(0.5)
    level += np.float32(LOD_BIAS)
    np.clip(level, np.float32(0.0), np.float32(top), out=level)
    base = np.minimum(level.astype(np.int32), np.int32(top - 1))  # level >= 0, so truncation is floor
    frac = level - base.astype(np.float32)
    scale = np.exp2(-base.astype(np.float32))
    atlas_y = np.take(surfaces.atlas_y, index)
    samples = []
    for k in (0, 1):
        map_x = coords[0] * scale + np.take(surfaces.level_x, base + np.int32(k))
        map_y = coords[1] * scale + atlas_y
        samples.append(_remap(atlas.image, map_x, map_y))
        scale *= np.float32(0.5)
    # Blend the two levels in 8 bits (half a grey level of rounding, below any sensor noise),
    # then apply each plane's RGB gain.
    image_shape = frac.shape if frac.ndim == 2 else (1, frac.size)  # OpenCV wants [rows, cols, 3]
    blended = cv2.blendLinear(samples[0].reshape(*image_shape, 3), samples[1].reshape(*image_shape, 3),
                              (1.0 - frac).reshape(image_shape), frac.reshape(image_shape))
    gain = np.take(surfaces.gain, index, axis=0).reshape(*image_shape, 3)
    colour = cv2.multiply(blended, gain, dtype=cv2.CV_32F).reshape(*frac.shape, 3)
    if not hit.all():
        colour[~hit] = _sky(geom, scene, x[~hit], y[~hit])
    return colour


def _edges(ids: np.ndarray, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels to anti-alias: those with a 4-neighbour that sees a different surface and differs from
    it by more than ``AA_CONTRAST`` grey levels (a crease between similar surfaces needs nothing).

    Returns rows [K], columns [K] and the distinct surfaces seen at each pixel and its 4
    neighbours [K, C] (-1 = none), which are the surfaces its footprint can meet.
    """
    h, w = ids.shape
    flat_image = image.reshape(-1, image.shape[-1])
    marked = np.zeros(h * w, bool)
    left_r, left_c = np.nonzero(ids[:, 1:] != ids[:, :-1])
    above = np.flatnonzero(ids[1:, :] != ids[:-1, :])  # flat index of the upper pixel of each pair
    for step, pairs in ((1, left_r * w + left_c), (w, above)):
        contrast = np.abs(flat_image[pairs] - flat_image[pairs + step]).max(axis=1, initial=0.0)
        strong = pairs[contrast > AA_CONTRAST]
        marked[strong] = True
        marked[strong + step] = True
    index = np.flatnonzero(marked)
    rows, cols = np.divmod(index, w)
    padded = np.pad(ids, 1, constant_values=-1)
    r, c = rows + 1, cols + 1
    seen = np.stack([padded[r, c], padded[r - 1, c], padded[r + 1, c], padded[r, c - 1], padded[r, c + 1]],
                    axis=1)
    seen.sort(axis=1)
    seen[:, 1:][seen[:, 1:] == seen[:, :-1]] = -1  # keep each surface once
    seen = -np.sort(-seen, axis=1)  # surfaces first, -1 after
    count = (seen >= 0).sum(axis=1)
    order = np.argsort(-count, kind="stable")  # pixels meeting most surfaces first (see _columns)
    return rows[order], cols[order], seen[order, :int(count.max(initial=0))]


def _box_filtered(geom: ViewGeometry, scene: Scene, atlas: TextureAtlas, surfaces: Surfaces, x: np.ndarray,
                  y: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """Box-filtered colour [K, 3] of pixels (x, y) [K] where the visible surface changes.

    ``AA_PATTERN`` depth samples per pixel, testing only the surfaces ``seen`` [K, C] around
    it (slivers thinner than a pixel may be missed), give each surface's coverage; each surface is
    shaded once, at the centroid of its samples (its texture is already filtered to the pixel),
    and the colours are weighted by coverage.
    """
    x, y = x.astype(np.float32), y.astype(np.float32)
    sub_x = x[None, :] + AA_PATTERN[:, :1]  # [S, K]
    sub_y = y[None, :] + AA_PATTERN[:, 1:]
    n_samples = len(AA_PATTERN)
    hits = cast_points(geom, sub_x, sub_y, seen).plane
    colour = np.zeros((len(x), 3), np.float32)
    for column, rows in [*_columns(seen), (np.full(len(x), -1), len(x))]:  # the last one: sky
        covered = hits[:, :rows] == column[None, :rows]
        count = covered.sum(axis=0)
        if not count.any():
            continue
        inv_count = 1.0 / np.maximum(count, 1).astype(np.float32)
        # Uncovered pixels (weight 0) are evaluated at their centre, where the values are sane.
        cx = np.where(count > 0, (sub_x[:, :rows] * covered).sum(axis=0) * inv_count, x[:rows])
        cy = np.where(count > 0, (sub_y[:, :rows] * covered).sum(axis=0) * inv_count, y[:rows])
        if column[0] >= 0:
            part = shade(geom, scene, atlas, surfaces, cx, cy, surface_at(geom, column[:rows], cx, cy))
        else:
            part = _sky(geom, scene, cx, cy)
        colour[:rows] += part * (count.astype(np.float32) / n_samples)[:, None]
    return colour


@dataclass(frozen=True)
class RenderedView:
    """One rendered view: image [H, W, 3] float32 (0..255), inverse depth [H, W] float32 (1/m, 0 = no
    surface) and visible plane [H, W] int32 (-1 = sky), all at pixel centres."""

    image: np.ndarray
    inverse_depth: np.ndarray
    plane: np.ndarray
    geometry: ViewGeometry


def render_view(scene: Scene, atlas: TextureAtlas, calib: Calibration, R: np.ndarray, c: np.ndarray,
                surfaces: Surfaces | None = None) -> RenderedView:
    """Ray-cast and texture one pinhole view (R camera to world [3, 3], centre c [3] m)."""
    geom = view_geometry(scene, calib, R, c)
    surfaces = surfaces or Surfaces.of(scene, atlas)
    buf = cast_grid(geom)
    xs = np.broadcast_to(np.arange(calib.width, dtype=np.float32)[None, :], buf.w.shape)
    ys = np.broadcast_to(np.arange(calib.height, dtype=np.float32)[:, None], buf.w.shape)
    image = shade(geom, scene, atlas, surfaces, xs, ys, buf)
    edge_y, edge_x, seen = _edges(buf.plane, image)
    if len(edge_y):
        image[edge_y, edge_x] = _box_filtered(geom, scene, atlas, surfaces, edge_x, edge_y, seen)
    return RenderedView(image, buf.w, buf.plane, geom)
