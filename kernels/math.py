"""Small device helpers: ellipsoid support points and curvature, safe normalisation, a sphere Newton step, bisection of sorted keys.

Quaternions are Warp's ``(x, y, z, w)``, body to world. See ``warpmag.kernels`` for all conventions.
"""

import math

import warp as wp

wp.set_module_options({"enable_backward": False})

# the device's only definition of mu0 (warpmag.constants is the host's; kernels import no host code)
MU_0_OVER_4PI = wp.constant(1.0e-7)  # mu0 / (4 pi) [T·m/A]
MU_0 = wp.constant(4.0 * math.pi * MU_0_OVER_4PI)  # [T·m/A], the same float64 as 4.0e-7 * pi


@wp.func
def find_sorted(keys: wp.array[wp.int32], count: int, key: int):
    """Index of ``key`` in the ascending ``keys[0:count]`` (bisection), -1 when it is absent."""
    lo = int(0)
    hi = count
    while lo < hi:
        mid = (lo + hi) / 2
        if keys[mid] < key:
            lo = mid + 1
        else:
            hi = mid
    if lo < count:
        if keys[lo] == key:
            return lo
    return -1


@wp.func
def safe_normalize(v: wp.vec3, fallback: wp.vec3):
    """Return ``v / |v|``, or ``fallback`` when ``|v|`` is (numerically) zero."""
    n = wp.length(v)
    if n > 1.0e-30:
        return v / n
    return fallback


@wp.func
def ellipsoid_support(q: wp.quat, axes: wp.vec3, d: wp.vec3):
    """Offset from the centre of the surface point farthest along direction ``d`` (world, unit).

    With M = R diag(a, b, c), the support point is M M^T d / |M^T d|.
    """
    db = wp.quat_rotate_inv(q, d)
    s = wp.vec3(axes[0] * db[0], axes[1] * db[1], axes[2] * db[2])
    h = wp.length(s)
    pb = wp.vec3(axes[0] * s[0], axes[1] * s[1], axes[2] * s[2]) / wp.max(h, 1.0e-30)
    return wp.quat_rotate(q, pb)


@wp.func
def ellipsoid_gaussian_radius(axes: wp.vec3, pb: wp.vec3):
    """Radius of Gaussian curvature 1/sqrt(K) of the ellipsoid at body-frame surface point ``pb``.

    K = 1 / (a^2 b^2 c^2 (x^2/a^4 + y^2/b^4 + z^2/c^4)^2).
    """
    a2 = axes[0] * axes[0]
    b2 = axes[1] * axes[1]
    c2 = axes[2] * axes[2]
    s = pb[0] * pb[0] / (a2 * a2) + pb[1] * pb[1] / (b2 * b2) + pb[2] * pb[2] / (c2 * c2)
    return axes[0] * axes[1] * axes[2] * s


@wp.func
def sphere_newton_step(m: wp.vec3, g: wp.vec3, hess: wp.mat33, phi: float):
    """Levenberg-shifted Newton step, in the tangent plane, for minimising f(n) over unit n.

    ``g`` and ``hess`` are the Euclidean gradient and Hessian of a function that is homogeneous
    of degree one (a support-function gap), ``phi`` its value at ``m``; on the sphere the
    Riemannian Hessian is the tangential Hessian minus phi. The smallest eigenvalue is lifted to
    at least 1e-3 of the Hessian's size, so the step always descends. Capped at length 0.5.
    """
    e = wp.vec3(1.0, 0.0, 0.0)
    if wp.abs(m[0]) > 0.6:
        e = wp.vec3(0.0, 1.0, 0.0)
    t1 = wp.normalize(wp.cross(m, e))
    t2 = wp.cross(m, t1)
    g1 = wp.dot(t1, g)
    g2 = wp.dot(t2, g)
    h11 = wp.dot(t1, hess * t1) - phi
    h12 = wp.dot(t1, hess * t2)
    h22 = wp.dot(t2, hess * t2) - phi
    lmin = 0.5 * (h11 + h22) - wp.sqrt(0.25 * (h11 - h22) * (h11 - h22) + h12 * h12)
    floor = 1.0e-3 * (wp.abs(h11) + wp.abs(h22)) + 1.0e-6
    if lmin < floor:
        h11 += floor - lmin
        h22 += floor - lmin
    det = h11 * h22 - h12 * h12
    step = (-(h22 * g1 - h12 * g2) / det) * t1 + (-(h11 * g2 - h12 * g1) / det) * t2
    sl = wp.length(step)
    if sl > 0.5:
        step = step * (0.5 / sl)
    return step
