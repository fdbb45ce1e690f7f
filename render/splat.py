"""Warp kernels of the ray-cast ellipsoid splat renderer (Klein & Ertl, section 4).

Conventions:

* Quaternions are Warp's ``(x, y, z, w)``, body to world; a particle's semi-axes ``(a, b, c)``
  lie along body x, y, z. Lengths are metres.
* Pixels: ``(px, py)`` with ``py = 0`` the **top** row; pixel centres sit at ``px + 0.5``.
  Normalised screen coordinates are ``sx = 2 (px + 0.5) / W - 1`` (right) and
  ``sy = 1 - 2 (py + 0.5) / H`` (up).
* A camera ray is ``origin + t * direction`` with a unit direction, so ``t`` is a distance [m].
  Perspective rays start at the eye; orthographic rays start on the image plane through the
  camera position. Only hits with ``t > 0`` count.
* The visibility buffer holds one ``uint64`` per pixel: the IEEE bits of the float32 hit
  distance in the high 32 bits and the particle id in the low 32. Positive floats order like
  their bit patterns, so ``wp.atomic_min`` on the packed key keeps the nearest hit, and on equal
  depth the lower id, which makes the result independent of thread order.
* Colours are linear RGB in [0, 1]; ``resolve_image`` box-filters and encodes sRGB.
"""

import warp as wp

from warpmag.kernels.math import safe_normalize

wp.set_module_options({"enable_backward": False})

EMPTY_KEY = wp.constant(wp.uint64(0xFFFFFFFFFFFFFFFF))  # visibility key of a pixel with no particle
T_MISS = wp.constant(1.0e30)  # [m] ray parameter meaning "no hit"
BOUNDS_EPS_PX = wp.constant(1.0e-3)  # [px] margin on splat rectangles against float32 round-off

PRIM_BOX = wp.constant(0)
PRIM_TUBE = wp.constant(1)  # capped hollow cylinder along local z; inner radius 0 gives a solid one
PRIM_SPHERE = wp.constant(2)

POLE_NORTH_COLOR = wp.constant(wp.vec3(0.62, 0.06, 0.05))  # linear RGB, magnet paint
POLE_SOUTH_COLOR = wp.constant(wp.vec3(0.05, 0.12, 0.50))


@wp.struct
class CameraParams:
    """Pinhole or orthographic camera at the render (supersampled) resolution."""

    position: wp.vec3  # eye (perspective) or image-plane centre (orthographic) [m]
    right: wp.vec3  # unit image x in world
    up: wp.vec3  # unit image up in world
    forward: wp.vec3  # unit viewing direction in world
    half_w: float  # perspective: tan of half the horizontal field of view; orthographic: half width [m]
    half_h: float  # perspective: tan of half the vertical field of view; orthographic: half height [m]
    ortho: int  # 1 orthographic, 0 perspective
    width: int  # [px]
    height: int  # [px]


@wp.struct
class ParticleParams:
    """Particles as the shading pass sees them."""

    pos: wp.array[wp.vec3]  # centres [m], shape (particle_count,)
    quat: wp.array[wp.quat]  # orientations (x, y, z, w), body to world
    axes: wp.array[wp.vec3]  # semi-axes (a, b, c) [m]
    color: wp.array[wp.vec3]  # linear RGB albedo, one per particle or a single one for all
    count: int
    bvh: wp.uint64  # wp.Bvh id over the particles' world AABBs (0 when there is none)


@wp.struct
class ScenePrims:
    """Scene solids (plate, magnets, coils, wires) as analytic primitives."""

    kind: wp.array[int]  # PRIM_BOX, PRIM_TUBE or PRIM_SPHERE
    center: wp.array[wp.vec3]  # [m]
    quat: wp.array[wp.quat]  # local to world; a tube's axis is local z
    size: wp.array[wp.vec3]  # box: half extents; tube: (outer radius, inner radius, half height); sphere: (r, 0, 0) [m]
    pole: wp.array[wp.vec3]  # world direction of the north pole, zero for a plain colour
    color: wp.array[wp.vec3]  # linear RGB albedo
    material: wp.array[wp.vec3]  # (roughness, metallic, paper grain amplitude)
    count: int


@wp.struct
class LightParams:
    """One distant light plus a sky/ground hemisphere ambient."""

    direction: wp.vec3  # unit vector towards the light
    color: wp.vec3  # radiance scale of the distant light
    sky: wp.vec3  # ambient radiance from +z
    ground: wp.vec3  # ambient radiance from -z
    background: wp.vec3  # colour of rays that hit nothing
    soft_angle: float  # [rad] angular radius of the light, jittered per sample for soft shadows
    shadow_eps: float  # [m] offset of shadow-ray origins along the normal
    ao_distance: float  # [m] reach of ambient-occlusion rays; 0 disables them
    shadows: int  # 0 none; 1 trace shadow (and AO) rays through the particle BVH; 2 light-space depth map
    aa: int  # supersampling factor (strata of the light jitter)
    seed: int


# --------------------------------------------------------------------------------------------
# Camera rays and ellipsoid geometry
# --------------------------------------------------------------------------------------------


@wp.func
def camera_ray(cam: CameraParams, px: int, py: int):
    """Ray through the centre of pixel (px, py): returns (origin [m], unit direction)."""
    sx = 2.0 * (float(px) + 0.5) / float(cam.width) - 1.0
    sy = 1.0 - 2.0 * (float(py) + 0.5) / float(cam.height)
    if cam.ortho == 1:
        origin = cam.position + cam.right * (sx * cam.half_w) + cam.up * (sy * cam.half_h)
        return origin, cam.forward
    d = cam.forward + cam.right * (sx * cam.half_w) + cam.up * (sy * cam.half_h)
    return cam.position, wp.normalize(d)


@wp.func
def ellipsoid_ray_local(origin: wp.vec3, direction: wp.vec3, center: wp.vec3, q: wp.quat, axes: wp.vec3):
    """Ray moved into the ellipsoid's unit-sphere space (paper eq. 7), re-based near the centre.

    The origin is first slid to the ray point closest to the centre, ``t0 = (c - o) . d``, so the
    object-space origin is O(1) instead of O(distance / semi-axis); this keeps the quadratic
    free of the float32 cancellation that ``e~ . e~ - 1`` suffers for a distant eye.

    Returns:
        (t0 [m], e~, d~): the ray is ``e~ + s d~`` in unit-sphere space and ``t = t0 + s`` in world.
    """
    t0 = wp.dot(center - origin, direction)
    p = origin + direction * t0 - center
    pb = wp.quat_rotate_inv(q, p)
    db = wp.quat_rotate_inv(q, direction)
    e = wp.cw_div(pb, axes)
    d = wp.cw_div(db, axes)
    return t0, e, d


@wp.func
def ellipsoid_ray_t(origin: wp.vec3, direction: wp.vec3, center: wp.vec3, q: wp.quat, axes: wp.vec3, t_min: float):
    """Distance [m] to the first ray/ellipsoid hit beyond ``t_min``, or ``T_MISS``."""
    t0, e, d = ellipsoid_ray_local(origin, direction, center, q, axes)
    # |e + s d|^2 = 1  ->  (d.d) s^2 + 2 (e.d) s + e.e - 1 = 0   (paper eq. 7)
    qa = wp.dot(d, d)
    qb = wp.dot(e, d)
    qc = wp.dot(e, e) - 1.0
    disc = qb * qb - qa * qc
    if disc < 0.0:
        return T_MISS
    sq = wp.sqrt(disc)
    t = t0 + (-qb - sq) / qa
    if t > t_min:
        return t
    t = t0 + (-qb + sq) / qa
    if t > t_min:
        return t
    return T_MISS


@wp.func
def ellipsoid_ray_normal(origin: wp.vec3, direction: wp.vec3, center: wp.vec3, q: wp.quat, axes: wp.vec3, t: float):
    """World unit normal at the hit of distance ``t`` (found by ``ellipsoid_ray_t``).

    The unit-sphere hit point is its own normal; it maps to world by the inverse transpose of
    M = R diag(a, b, c), that is R diag(1/a, 1/b, 1/c).
    """
    t0, e, d = ellipsoid_ray_local(origin, direction, center, q, axes)
    s_obj = e + d * (t - t0)
    n = wp.quat_rotate(q, wp.cw_div(s_obj, axes))
    return safe_normalize(n, -direction)


@wp.func
def ellipsoid_camera_shape(cam: CameraParams, q: wp.quat, axes: wp.vec3):
    """S = Mc Mc^T with Mc = Rc^T R diag(a, b, c): the ellipsoid's shape in camera axes [m^2].

    Returns the six entries (Sxx, Syy, Szz, Sxy, Sxz, Syz) as two vec3s, x = right, y = up,
    z = forward.
    """
    bx = wp.quat_rotate(q, wp.vec3(axes[0], 0.0, 0.0))
    by = wp.quat_rotate(q, wp.vec3(0.0, axes[1], 0.0))
    bz = wp.quat_rotate(q, wp.vec3(0.0, 0.0, axes[2]))
    # columns of Mc in camera axes
    cx = wp.vec3(wp.dot(cam.right, bx), wp.dot(cam.up, bx), wp.dot(cam.forward, bx))
    cy = wp.vec3(wp.dot(cam.right, by), wp.dot(cam.up, by), wp.dot(cam.forward, by))
    cz = wp.vec3(wp.dot(cam.right, bz), wp.dot(cam.up, bz), wp.dot(cam.forward, bz))
    diag = wp.cw_mul(cx, cx) + wp.cw_mul(cy, cy) + wp.cw_mul(cz, cz)
    off = wp.vec3(
        cx[0] * cx[1] + cy[0] * cy[1] + cz[0] * cz[1],
        cx[0] * cx[2] + cy[0] * cy[2] + cz[0] * cz[2],
        cx[1] * cx[2] + cy[1] * cy[2] + cz[1] * cz[2],
    )
    return diag, off


@wp.func
def tangent_slopes(k0: float, cz: float, s_kk: float, s_kz: float, s_zz: float):
    """Slopes k = x/z of the two planes through the eye tangent to the ellipsoid.

    A plane through the eye with normal n = (1, 0, -k) (camera axes) touches the ellipsoid
    (centre c, shape S) when n^T S n = (n . c)^2, the dual-quadric condition pi^T Q* pi = 0.
    Writing k = k0 + delta with k0 = cx / cz gives, without cancellation,

        alpha delta^2 - 2 beta delta - gamma = 0,
        alpha = cz^2 - Szz,  beta = k0 Szz - Sxz,  gamma = Sxx - 2 k0 Sxz + k0^2 Szz,

    so k = k0 + (beta -+ sqrt(beta^2 + alpha gamma)) / alpha (alpha > 0: wholly in front).
    """
    alpha = cz * cz - s_zz
    beta = k0 * s_zz - s_kz
    gamma = s_kk - 2.0 * k0 * s_kz + k0 * k0 * s_zz
    root = wp.sqrt(wp.max(beta * beta + alpha * gamma, 0.0))
    return k0 + (beta - root) / alpha, k0 + (beta + root) / alpha


@wp.func
def screen_rect_to_pixels(cam: CameraParams, sx_lo: float, sx_hi: float, sy_lo: float, sy_hi: float):
    """Inclusive pixel rectangle (x0, y0, x1, y1) of the pixel centres inside a screen rectangle."""
    w = float(cam.width)
    h = float(cam.height)
    x0 = int(wp.ceil((sx_lo + 1.0) * 0.5 * w - 0.5 - BOUNDS_EPS_PX))
    x1 = int(wp.floor((sx_hi + 1.0) * 0.5 * w - 0.5 + BOUNDS_EPS_PX))
    y0 = int(wp.ceil((1.0 - sy_hi) * 0.5 * h - 0.5 - BOUNDS_EPS_PX))
    y1 = int(wp.floor((1.0 - sy_lo) * 0.5 * h - 0.5 + BOUNDS_EPS_PX))
    x0 = wp.max(x0, 0)
    y0 = wp.max(y0, 0)
    x1 = wp.min(x1, cam.width - 1)
    y1 = wp.min(y1, cam.height - 1)
    return wp.vec4i(x0, y0, x1, y1)


@wp.func
def splat_rect_tight(cam: CameraParams, center: wp.vec3, q: wp.quat, axes: wp.vec3):
    """Exact screen bounding rectangle of the projected ellipsoid, as inclusive pixels.

    Orthographic: the projected ellipse's half extents are sqrt(Sxx), sqrt(Syy). Perspective:
    the silhouette is a conic; its bounding lines are images of the tangent planes through the
    eye (``tangent_slopes``). An ellipsoid that reaches behind the eye gets the full screen.
    Returns (x0, y0, x1, y1); x1 < x0 or y1 < y0 means empty.
    """
    rel = center - cam.position
    c = wp.vec3(wp.dot(rel, cam.right), wp.dot(rel, cam.up), wp.dot(rel, cam.forward))
    diag, off = ellipsoid_camera_shape(cam, q, axes)
    hz = wp.sqrt(diag[2])
    if c[2] + hz <= 0.0:
        return wp.vec4i(0, 0, -1, -1)
    if cam.ortho == 1:
        hx = wp.sqrt(diag[0])
        hy = wp.sqrt(diag[1])
        return screen_rect_to_pixels(
            cam, (c[0] - hx) / cam.half_w, (c[0] + hx) / cam.half_w, (c[1] - hy) / cam.half_h, (c[1] + hy) / cam.half_h
        )
    if c[2] - hz <= 0.0:
        return wp.vec4i(0, 0, cam.width - 1, cam.height - 1)
    kx0, kx1 = tangent_slopes(c[0] / c[2], c[2], diag[0], off[1], diag[2])
    ky0, ky1 = tangent_slopes(c[1] / c[2], c[2], diag[1], off[2], diag[2])
    return screen_rect_to_pixels(cam, kx0 / cam.half_w, kx1 / cam.half_w, ky0 / cam.half_h, ky1 / cam.half_h)


@wp.func
def project_to_screen(cam: CameraParams, p: wp.vec3):
    """Normalised screen coordinates (sx, sy) of world point p (in front of a perspective eye)."""
    rel = p - cam.position
    x = wp.dot(rel, cam.right)
    y = wp.dot(rel, cam.up)
    if cam.ortho == 1:
        return wp.vec2(x / cam.half_w, y / cam.half_h)
    z = wp.dot(rel, cam.forward)
    return wp.vec2(x / (z * cam.half_w), y / (z * cam.half_h))


@wp.func
def splat_rect_square(cam: CameraParams, center: wp.vec3, q: wp.quat, axes: wp.vec3):
    """The paper's square point sprite (section 4.1), as inclusive pixels, for comparison.

    The eight corners of the ellipsoid's oriented bounding box are projected; the sprite is the
    square whose side is the longer edge of their axis-aligned rectangle, centred on it.
    """
    rel = center - cam.position
    cz = wp.dot(rel, cam.forward)
    diag, off = ellipsoid_camera_shape(cam, q, axes)
    hz = wp.sqrt(diag[2])
    if cz + hz <= 0.0:
        return wp.vec4i(0, 0, -1, -1)
    if cam.ortho == 0 and cz - 1.733 * wp.max(axes[0], wp.max(axes[1], axes[2])) <= 0.0:
        return wp.vec4i(0, 0, cam.width - 1, cam.height - 1)
    lo = wp.vec2(1.0e30, 1.0e30)
    hi = wp.vec2(-1.0e30, -1.0e30)
    for corner in range(8):
        sx = float(2 * (corner & 1) - 1)
        sy = float((corner & 2) - 1)
        sz = float((corner & 4) // 2 - 1)
        p = center + wp.quat_rotate(q, wp.vec3(sx * axes[0], sy * axes[1], sz * axes[2]))
        s = project_to_screen(cam, p)
        lo = wp.min(lo, s)
        hi = wp.max(hi, s)
    # the sprite is square in pixels: compare edges in pixel units
    ex = (hi[0] - lo[0]) * 0.5 * float(cam.width)
    ey = (hi[1] - lo[1]) * 0.5 * float(cam.height)
    side = wp.max(ex, ey)
    mx = 0.5 * (hi[0] + lo[0])
    my = 0.5 * (hi[1] + lo[1])
    hx = side / float(cam.width)
    hy = side / float(cam.height)
    return screen_rect_to_pixels(cam, mx - hx, mx + hx, my - hy, my + hy)


@wp.func
def rect_pixel_count(r: wp.vec4i):
    """Number of pixels in an inclusive rectangle (0 when empty)."""
    if r[2] < r[0] or r[3] < r[1]:
        return 0
    return (r[2] - r[0] + 1) * (r[3] - r[1] + 1)


@wp.func
def pack_depth_id(t: float, particle: int):
    """Visibility key: float32 bits of the distance (high word) and the particle id (low word)."""
    bits = wp.cast(t, wp.uint32)
    return (wp.uint64(bits) << wp.uint64(32)) | wp.uint64(particle)


@wp.func
def unpack_id(key: wp.uint64):
    """Particle id of a visibility key (-1 for an empty pixel)."""
    if key == EMPTY_KEY:
        return -1
    return int(wp.uint32(key & wp.uint64(0xFFFFFFFF)))


@wp.func
def unpack_depth(key: wp.uint64):
    """Hit distance [m] of a visibility key (``T_MISS`` for an empty pixel)."""
    if key == EMPTY_KEY:
        return T_MISS
    return wp.cast(wp.uint32(key >> wp.uint64(32)), wp.float32)


# --------------------------------------------------------------------------------------------
# Visibility kernels
# --------------------------------------------------------------------------------------------


@wp.kernel
def compute_splat_rects(
    # Camera:
    cam: CameraParams,
    square: int,
    # Particles:
    particle_pos: wp.array[wp.vec3],
    particle_quat: wp.array[wp.quat],
    particle_axes: wp.array[wp.vec3],
    # Out:
    splat_rect: wp.array[wp.vec4i],
    splat_count: wp.array[int],
):
    """Pass 1: each particle's screen rectangle and its fragment (pixel) count."""
    i = wp.tid()
    if square == 1:
        r = splat_rect_square(cam, particle_pos[i], particle_quat[i], particle_axes[i])
    else:
        r = splat_rect_tight(cam, particle_pos[i], particle_quat[i], particle_axes[i])
    splat_rect[i] = r
    splat_count[i] = rect_pixel_count(r)


@wp.kernel
def rasterize_splats(
    # Camera:
    cam: CameraParams,
    # Particles:
    particle_pos: wp.array[wp.vec3],
    particle_quat: wp.array[wp.quat],
    particle_axes: wp.array[wp.vec3],
    particle_count: int,
    # Splats:
    splat_rect: wp.array[wp.vec4i],
    splat_offset: wp.array[int],
    # Out:
    pixel_key: wp.array2d[wp.uint64],
    hit_count: wp.array[int],
):
    """Pass 2: one thread per (particle, pixel in its rectangle); nearest hit wins by atomic min.

    ``splat_offset`` is the inclusive prefix sum of the fragment counts, so the particle owning
    fragment ``tid`` is the first one whose offset exceeds ``tid`` (binary search).
    """
    tid = wp.tid()
    lo = int(0)
    hi = particle_count - 1
    while lo < hi:
        mid = (lo + hi) // 2
        if splat_offset[mid] > tid:
            hi = mid
        else:
            lo = mid + 1
    i = lo
    r = splat_rect[i]
    w = r[2] - r[0] + 1
    local = tid - (splat_offset[i] - rect_pixel_count(r))
    px = r[0] + local % w
    py = r[1] + local // w
    origin, direction = camera_ray(cam, px, py)
    t = ellipsoid_ray_t(origin, direction, particle_pos[i], particle_quat[i], particle_axes[i], 0.0)
    if t < T_MISS:
        wp.atomic_min(pixel_key, py, px, pack_depth_id(t, i))
        wp.atomic_add(hit_count, 0, 1)


@wp.kernel
def raycast_bvh_primary(
    # Camera:
    cam: CameraParams,
    # Particles:
    particle_pos: wp.array[wp.vec3],
    particle_quat: wp.array[wp.quat],
    particle_axes: wp.array[wp.vec3],
    particle_bvh: wp.uint64,
    # Out:
    pixel_key: wp.array2d[wp.uint64],
):
    """Baseline visibility: one thread per pixel, BVH ray query, exact ellipsoid test per candidate."""
    py, px = wp.tid()
    origin, direction = camera_ray(cam, px, py)
    best_t = float(T_MISS)
    best_i = int(-1)
    query = wp.bvh_query_ray(particle_bvh, origin, direction)
    i = int(0)
    while wp.bvh_query_next(query, i, best_t):
        t = ellipsoid_ray_t(origin, direction, particle_pos[i], particle_quat[i], particle_axes[i], 0.0)
        if t < best_t or (t == best_t and i < best_i):
            best_t = t
            best_i = i
    if best_i >= 0:
        pixel_key[py, px] = pack_depth_id(best_t, best_i)
    else:
        pixel_key[py, px] = EMPTY_KEY


@wp.kernel
def compute_particle_aabbs(
    # Particles:
    particle_pos: wp.array[wp.vec3],
    particle_quat: wp.array[wp.quat],
    particle_axes: wp.array[wp.vec3],
    # Out:
    aabb_lower: wp.array[wp.vec3],
    aabb_upper: wp.array[wp.vec3],
):
    """Tight world AABB of each ellipsoid: half extent along axis k is sqrt((M M^T)_kk)."""
    i = wp.tid()
    m = wp.quat_to_matrix(particle_quat[i]) * wp.diag(particle_axes[i])
    h = wp.vec3(wp.length(m[0]), wp.length(m[1]), wp.length(m[2]))
    aabb_lower[i] = particle_pos[i] - h
    aabb_upper[i] = particle_pos[i] + h


@wp.kernel
def decode_visibility(
    pixel_key: wp.array2d[wp.uint64],
    # Out:
    pixel_id: wp.array2d[int],
    pixel_depth: wp.array2d[float],
):
    """Split the packed keys into particle ids (-1 empty) and distances [m] (``T_MISS`` empty)."""
    y, x = wp.tid()
    key = pixel_key[y, x]
    pixel_id[y, x] = unpack_id(key)
    pixel_depth[y, x] = unpack_depth(key)


# --------------------------------------------------------------------------------------------
# Scene primitives
# --------------------------------------------------------------------------------------------


@wp.func
def ray_box(o: wp.vec3, d: wp.vec3, half: wp.vec3, t_min: float):
    """Slab test in the box's local frame: (t, local outward normal) of the first hit beyond t_min."""
    t_near = float(-1.0e30)
    t_far = float(1.0e30)
    n_near = wp.vec3(0.0)
    n_far = wp.vec3(0.0)
    for k in range(3):
        if wp.abs(d[k]) < 1.0e-12:
            if wp.abs(o[k]) > half[k]:
                return T_MISS, n_near
        else:
            inv = 1.0 / d[k]
            t1 = (-half[k] - o[k]) * inv
            t2 = (half[k] - o[k]) * inv
            nk = wp.vec3(0.0)
            nk[k] = -wp.sign(d[k])
            if wp.min(t1, t2) > t_near:
                t_near = wp.min(t1, t2)
                n_near = nk
            if wp.max(t1, t2) < t_far:
                t_far = wp.max(t1, t2)
                n_far = -nk
    if t_near > t_far:
        return T_MISS, n_near
    if t_near > t_min:
        return t_near, n_near
    if t_far > t_min:
        return t_far, n_far
    return T_MISS, n_near


@wp.func
def ray_tube(o: wp.vec3, d: wp.vec3, size: wp.vec3, t_min: float):
    """First hit beyond t_min of a capped hollow cylinder along local z.

    ``size`` = (outer radius, inner radius, half height). Every boundary surface (outer wall,
    inner wall, the two annular caps) is tried; the nearest valid crossing wins.
    Returns (t, local outward normal).
    """
    r_out = size[0]
    r_in = size[1]
    hh = size[2]
    best = float(T_MISS)
    best_n = wp.vec3(0.0, 0.0, 1.0)
    a = d[0] * d[0] + d[1] * d[1]
    if a > 1.0e-20:
        b = o[0] * d[0] + o[1] * d[1]
        cc = o[0] * o[0] + o[1] * o[1]
        for wall in range(2):
            r = r_out
            sgn = 1.0
            if wall == 1:
                r = r_in
                sgn = -1.0
            if r > 0.0:
                disc = b * b - a * (cc - r * r)
                if disc >= 0.0:
                    sq = wp.sqrt(disc)
                    for root in range(2):
                        t = (-b - sq) / a
                        if root == 1:
                            t = (-b + sq) / a
                        z = o[2] + t * d[2]
                        if t > t_min and t < best and wp.abs(z) <= hh:
                            p = o + d * t
                            best = t
                            best_n = wp.normalize(wp.vec3(p[0], p[1], 0.0)) * sgn
    if wp.abs(d[2]) > 1.0e-20:
        for cap in range(2):
            zc = hh
            if cap == 1:
                zc = -hh
            t = (zc - o[2]) / d[2]
            p = o + d * t
            rho2 = p[0] * p[0] + p[1] * p[1]
            if t > t_min and t < best and rho2 <= r_out * r_out and rho2 >= r_in * r_in:
                best = t
                best_n = wp.vec3(0.0, 0.0, wp.sign(zc))
    return best, best_n


@wp.func
def ray_sphere_local(o: wp.vec3, d: wp.vec3, r: float, t_min: float):
    """First hit beyond t_min of a sphere of radius r at the local origin: (t, normal)."""
    t0 = -wp.dot(o, d)
    p = o + d * t0
    disc = r * r - wp.dot(p, p)
    if disc < 0.0:
        return T_MISS, wp.vec3(0.0, 0.0, 1.0)
    sq = wp.sqrt(disc)
    t = t0 - sq
    if t <= t_min:
        t = t0 + sq
    if t <= t_min:
        return T_MISS, wp.vec3(0.0, 0.0, 1.0)
    return t, wp.normalize(o + d * t)


@wp.func
def ray_prim(prims: ScenePrims, k: int, origin: wp.vec3, direction: wp.vec3, t_min: float):
    """First hit of scene primitive k beyond t_min: (t [m], world unit normal)."""
    q = prims.quat[k]
    o = wp.quat_rotate_inv(q, origin - prims.center[k])
    d = wp.quat_rotate_inv(q, direction)
    kind = prims.kind[k]
    t = float(T_MISS)
    n = wp.vec3(0.0, 0.0, 1.0)
    if kind == PRIM_BOX:
        t, n = ray_box(o, d, prims.size[k], t_min)
    elif kind == PRIM_TUBE:
        t, n = ray_tube(o, d, prims.size[k], t_min)
    else:
        t, n = ray_sphere_local(o, d, prims.size[k][0], t_min)
    return t, wp.quat_rotate(q, n)


@wp.func
def nearest_prim(prims: ScenePrims, origin: wp.vec3, direction: wp.vec3, t_min: float):
    """Nearest scene primitive along a ray: (t [m], prim index or -1, world normal)."""
    best = float(T_MISS)
    best_k = int(-1)
    best_n = wp.vec3(0.0, 0.0, 1.0)
    for k in range(prims.count):
        t, n = ray_prim(prims, k, origin, direction, t_min)
        if t < best:
            best = t
            best_k = k
            best_n = n
    return best, best_k, best_n


@wp.func
def prim_albedo(prims: ScenePrims, k: int, p: wp.vec3):
    """Albedo of scene primitive k at world point p: pole halves for magnets, grain for paper."""
    pole = prims.pole[k]
    if wp.length_sq(pole) > 0.0:
        if wp.dot(p - prims.center[k], pole) >= 0.0:
            return POLE_NORTH_COLOR
        return POLE_SOUTH_COLOR
    col = prims.color[k]
    grain = prims.material[k][2]
    if grain > 0.0:
        # paper: fibres at ~0.3 mm and blotches at ~3 mm, as Perlin noise in world x, y [m]
        fine = wp.noise(wp.uint32(17), wp.vec2(p[0], p[1]) * 3000.0)
        coarse = wp.noise(wp.uint32(29), wp.vec2(p[0], p[1]) * 300.0)
        col = col * (1.0 + grain * (0.6 * fine + 0.4 * coarse))
    return col


# --------------------------------------------------------------------------------------------
# Shading
# --------------------------------------------------------------------------------------------


@wp.func
def shadow_ray_blocked(
    particles: ParticleParams, prims: ScenePrims, origin: wp.vec3, direction: wp.vec3, t_max: float, self_id: int
):
    """True when a particle (other than ``self_id``) or a scene solid lies on the ray within t_max."""
    if particles.bvh != wp.uint64(0):
        query = wp.bvh_query_ray(particles.bvh, origin, direction)
        i = int(0)
        while wp.bvh_query_next(query, i, t_max):
            if i != self_id:
                t = ellipsoid_ray_t(origin, direction, particles.pos[i], particles.quat[i], particles.axes[i], 0.0)
                if t < t_max:
                    return True
    t_prim, k, n = nearest_prim(prims, origin, direction, 0.0)
    return t_prim < t_max


@wp.func
def shadow_map_blocked(
    lcam: CameraParams, lkeys: wp.array2d[wp.uint64], p: wp.vec3, self_id: int, jx: float, jy: float, bias: float
):
    """True when the light-space depth map holds a particle (other than ``self_id``) nearer the
    light than ``p`` by more than ``bias`` [m]; ``jx``, ``jy`` jitter the lookup [texels]."""
    rel = p - lcam.position
    sx = wp.dot(rel, lcam.right) / lcam.half_w
    sy = wp.dot(rel, lcam.up) / lcam.half_h
    ix = int(wp.floor((sx + 1.0) * 0.5 * float(lcam.width) + jx))
    iy = int(wp.floor((1.0 - sy) * 0.5 * float(lcam.height) + jy))
    if ix < 0 or iy < 0 or ix >= lcam.width or iy >= lcam.height:
        return False
    key = lkeys[iy, ix]
    occ = unpack_id(key)
    if occ < 0 or occ == self_id:
        return False
    return unpack_depth(key) < wp.dot(rel, lcam.forward) - bias


@wp.kernel
def particle_bounds(pos: wp.array[wp.vec3], axes: wp.array[wp.vec3], lo: wp.array[wp.vec3], hi: wp.array[wp.vec3]):
    """World AABB of all particles (bounding spheres of radius a); min/max atomics are order-free."""
    i = wp.tid()
    r = axes[i][0]
    p = pos[i]
    wp.atomic_min(lo, 0, p - wp.vec3(r))
    wp.atomic_max(hi, 0, p + wp.vec3(r))


@wp.func
def cone_sample(axis: wp.vec3, angle: float, u1: float, u2: float):
    """Direction within ``angle`` [rad] of the unit ``axis``, uniform over the disc of the cone."""
    helper = wp.vec3(1.0, 0.0, 0.0)
    if wp.abs(axis[0]) > 0.9:
        helper = wp.vec3(0.0, 1.0, 0.0)
    t1 = wp.normalize(wp.cross(axis, helper))
    t2 = wp.cross(axis, t1)
    r = angle * wp.sqrt(u1)
    phi = 2.0 * wp.pi * u2
    return wp.normalize(axis + t1 * (r * wp.cos(phi)) + t2 * (r * wp.sin(phi)))


@wp.func
def hemisphere_sample(n: wp.vec3, u1: float, u2: float):
    """Cosine-weighted direction about the unit normal n."""
    helper = wp.vec3(1.0, 0.0, 0.0)
    if wp.abs(n[0]) > 0.9:
        helper = wp.vec3(0.0, 1.0, 0.0)
    t1 = wp.normalize(wp.cross(n, helper))
    t2 = wp.cross(n, t1)
    r = wp.sqrt(u1)
    phi = 2.0 * wp.pi * u2
    return wp.normalize(t1 * (r * wp.cos(phi)) + t2 * (r * wp.sin(phi)) + n * wp.sqrt(wp.max(1.0 - u1, 0.0)))


@wp.func
def surface_radiance(
    light: LightParams,
    albedo: wp.vec3,
    material: wp.vec3,
    n: wp.vec3,
    view: wp.vec3,
    to_light: wp.vec3,
    visibility: float,
    ambient_vis: float,
):
    """Blinn-Phong with a metallic split and a sky/ground ambient; material = (roughness, metallic, -).

    The metallic share reflects the ambient sky along the mirror direction, which gives iron its
    grey sheen; the diffuse share is Lambertian.
    """
    rough = material[0]
    metal = material[1]
    ndl = wp.max(wp.dot(n, to_light), 0.0)
    h = wp.normalize(to_light + view)
    shininess = 2.0 / wp.max(rough * rough * rough * rough, 1.0e-4) - 2.0
    spec_col = wp.vec3(0.04) * (1.0 - metal) + albedo * metal
    ndh = wp.max(wp.dot(n, h), 0.0)
    # normalised Blinn-Phong lobe
    spec = spec_col * ((shininess + 8.0) / (8.0 * wp.pi) * wp.pow(ndh, shininess))
    diffuse = albedo * ((1.0 - metal) / wp.pi)
    direct = wp.cw_mul(diffuse + spec, light.color) * (ndl * visibility)
    sky_w = 0.5 + 0.5 * n[2]
    amb = light.sky * sky_w + light.ground * (1.0 - sky_w)
    refl = n * (2.0 * wp.dot(n, view)) - view
    env_w = 0.5 + 0.5 * refl[2]
    env = light.sky * env_w + light.ground * (1.0 - env_w)
    ambient = wp.cw_mul(albedo * (1.0 - metal), amb) + wp.cw_mul(spec_col, env) * (0.6 + 0.4 * (1.0 - rough))
    return direct + ambient * ambient_vis


@wp.kernel
def shade_pixels(
    # Camera and lights:
    cam: CameraParams,
    light: LightParams,
    # Particles and scene:
    particles: ParticleParams,
    particle_material: wp.vec3,
    prims: ScenePrims,
    pixel_key: wp.array2d[wp.uint64],
    light_cam: CameraParams,
    light_key: wp.array2d[wp.uint64],
    # Out:
    pixel_color: wp.array2d[wp.vec3],
):
    """Shading pass: nearest of the particle hit (re-intersected) and the scene solids, lit.

    Shadows: ``light.shadows`` 1 traces a ray through the particle BVH and the solids; 2 looks the
    particles up in ``light_key``, the depth map seen from the light by ``light_cam`` (one jittered
    texel per sample: the supersampling filters the edge), and traces the solids only.
    """
    py, px = wp.tid()
    origin, direction = camera_ray(cam, px, py)
    key = pixel_key[py, px]
    pid = unpack_id(key)
    t_part = unpack_depth(key)
    t_prim, k, n_prim = nearest_prim(prims, origin, direction, 0.0)
    if pid < 0 and k < 0:
        sy = 1.0 - 2.0 * (float(py) + 0.5) / float(cam.height)
        pixel_color[py, px] = light.background * (0.85 + 0.15 * sy)
        return
    n = n_prim
    albedo = wp.vec3(0.0)
    material = wp.vec3(0.0)
    t = t_prim
    self_id = int(-1)
    if pid >= 0 and t_part <= t_prim:
        t = t_part
        self_id = pid
        n = ellipsoid_ray_normal(
            origin, direction, particles.pos[pid], particles.quat[pid], particles.axes[pid], t_part
        )
        albedo = particles.color[wp.min(pid, particles.color.shape[0] - 1)]
        material = particle_material
    else:
        albedo = prim_albedo(prims, k, origin + direction * t_prim)
        material = prims.material[k]
    view = -direction
    if wp.dot(n, view) < 0.0:
        n = -n  # seen from inside a hollow solid: light its inner face
    p = origin + direction * t
    rng = wp.rand_init(light.seed, py * cam.width + px)
    # stratified jitter of the light direction over the aa x aa block: soft penumbrae
    strata = wp.max(light.aa, 1)
    u1 = (float(py % strata) + wp.randf(rng)) / float(strata)
    u2 = (float(px % strata) + wp.randf(rng)) / float(strata)
    to_light = cone_sample(light.direction, light.soft_angle, u1, u2)
    visibility = float(1.0)
    ambient_vis = float(1.0)
    if light.shadows == 2:
        ray_o = p + n * light.shadow_eps
        if wp.dot(n, to_light) > 0.0:
            texel = 2.0 * light_cam.half_w / float(light_cam.width)
            jx = 2.0 * u2 - 1.0
            jy = 2.0 * u1 - 1.0
            if shadow_map_blocked(light_cam, light_key, p, self_id, jx, jy, 2.0 * texel + light.shadow_eps):
                visibility = 0.0
            else:
                t_blk, k_blk, n_blk = nearest_prim(prims, ray_o, to_light, 0.0)
                if t_blk < 1.0e30:
                    visibility = 0.0
    if light.shadows == 1:
        ray_o = p + n * light.shadow_eps
        if wp.dot(n, to_light) > 0.0:
            if shadow_ray_blocked(particles, prims, ray_o, to_light, 1.0e30, self_id):
                visibility = 0.0
        if light.ao_distance > 0.0:
            ao_dir = hemisphere_sample(n, wp.randf(rng), wp.randf(rng))
            if shadow_ray_blocked(particles, prims, ray_o, ao_dir, light.ao_distance, self_id):
                ambient_vis = 0.35
    pixel_color[py, px] = surface_radiance(light, albedo, material, n, view, to_light, visibility, ambient_vis)


@wp.func
def linear_to_srgb(c: float):
    """sRGB transfer function of a linear value, clamped to [0, 1]."""
    x = wp.clamp(c, 0.0, 1.0)
    if x <= 0.0031308:
        return 12.92 * x
    return 1.055 * wp.pow(x, 1.0 / 2.4) - 0.055


@wp.kernel
def resolve_image(
    pixel_color: wp.array2d[wp.vec3],
    aa: int,
    # Out:
    image: wp.array3d[wp.uint8],
):
    """Box-filter each aa x aa block of linear colour, encode sRGB, write 8-bit RGB."""
    y, x = wp.tid()
    acc = wp.vec3(0.0)
    for j in range(aa):
        for i in range(aa):
            acc += pixel_color[y * aa + j, x * aa + i]
    acc = acc / float(aa * aa)
    for ch in range(3):
        image[y, x, ch] = wp.uint8(int(linear_to_srgb(acc[ch]) * 255.0 + 0.5))
