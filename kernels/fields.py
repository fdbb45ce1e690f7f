"""Static field sources on the device: B [T] and G = dB/dx [T/m] from flat source records.

Conventions: SI units; the field is the flux density B [T] (H = B / mu0 outside matter).
Quaternions are Warp's ``(x, y, z, w)``, body to world. ``G[i, j] = dB_i / dx_j``.

A superposition is three kernel parameters, built by ``warpmag.fields.Superposition.to_device``:

* ``source_kind: wp.array[wp.int32]`` one code per source (``KIND_*`` below),
* ``source_data: wp.array[wp.float32]`` ``SOURCE_STRIDE`` floats per source, laid out as
  ``warpmag.fields.<Source>.record_layout`` names them,
* ``source_count: int`` (0 is fine: the loop does not run and B = 0).

Any kernel can call :func:`eval_field`, :func:`eval_field_gradient` or
:func:`eval_field_and_gradient` with them. All maths is float32; the formulas are the
cancellation-free ones of ``warpmag/fields.py`` (derivations in docs/design/magnetics.md), and
their float32 error is measured by tests/test_fields.py and benchmarks/bench_fields.py.
"""

import functools
import math

import warp as wp

from .math import MU_0, MU_0_OVER_4PI

wp.set_module_options({"enable_backward": False})

SOURCE_STRIDE = wp.constant(16)  # floats per source record
KIND_UNIFORM = wp.constant(0)
KIND_DIPOLE = wp.constant(1)
KIND_WIRE = wp.constant(2)
KIND_LOOP = wp.constant(3)
KIND_SHEET = wp.constant(4)
KIND_CUBOID = wp.constant(5)
KIND_SPHERE = wp.constant(6)

PI = wp.constant(math.pi)
# Bulirsch/AGM stopping rule: at exit the relative gap is < 2e-4, and the next (quadratic) step
# would change the result by ~1e-9, below float32 resolution.
CEL_TOL = wp.constant(2.0e-4)
CEL_MAX_ITER = wp.constant(20)
# Far field: every exact magnet/sheet formula is a difference of end/corner terms that cancel as
# (size/r)^3, so float32 loses ~eps (r/size)^3 (measured 1e-4 at 8 sizes). Beyond FAR_RATIO times
# the source's bounding radius the device instead integrates the magnetisation with 4-point
# Gauss-Legendre nodes (cuboid: 64 dipoles, sheet: 4 loops); that rule converges like
# (2 r / size)^-8, i.e. < 1e-7 relative from r = FAR_RATIO * radius on.
FAR_RATIO = wp.constant(4.0)
GL4_X = wp.constant(wp.vec4(-0.8611363115940526, -0.3399810435848563, 0.3399810435848563, 0.8611363115940526))
GL4_NODES = wp.constant(64)  # 4 x 4 x 4 Gauss-Legendre nodes of the far cuboid
GL4_W = wp.constant(wp.vec4(0.3478548451374538, 0.6521451548625461, 0.6521451548625461, 0.3478548451374538))


@wp.func
def _rec3(data: wp.array[wp.float32], base: int, k: int):
    return wp.vec3(data[base + k], data[base + k + 1], data[base + k + 2])


@wp.func
def cel_general(kc: float, p: float, c: float, s: float):
    """Bulirsch's cel(kc, p, c, s) (general complete elliptic integral), kc != 0, float32."""
    pp = float(0.0)
    cc = c
    ss = s
    if p > 0.0:
        pp = wp.sqrt(p)
        ss = s / pp
    else:
        f = kc * kc
        q = 1.0 - f
        g = 1.0 - p
        f = f - p
        q = q * (s - c * p)
        pp = wp.sqrt(f / g)
        cc = (c - s) / g
        ss = -q / (g * g * pp) + cc * pp
    em = float(1.0)
    qc = wp.abs(kc)
    kk = qc
    for _it in range(CEL_MAX_ITER):
        g = kk / pp
        c_new = cc + ss / pp
        ss = 2.0 * (ss + cc * g)
        cc = c_new
        pp = pp + g
        g = em
        em = em + qc
        if wp.abs(g - qc) <= g * CEL_TOL:
            break
        qc = 2.0 * wp.sqrt(kk)
        kk = em * qc
    return 0.5 * PI * (ss + cc * em) / (em * (em + pp))


@wp.func
def elliptic_kbs(kc: float):
    """(K, B, S) of kc = sqrt(1 - m): K(m), B = (E - kc^2 K)/m, S = (2B - K)/m, all cancellation-free.

    One AGM run with three (c, s) pairs; the first step is unrolled so that S carries the
    factor m divided out exactly (S(0) = -pi/16).
    """
    p = 1.0 + kc
    em = 1.0 + kc
    c = wp.vec3(2.0, 1.0, 0.0)
    s = wp.vec3(2.0 * (1.0 + kc), 2.0 * kc, -2.0 / (1.0 + kc))
    g = float(1.0)
    qc = kc
    kk = kc
    for _it in range(CEL_MAX_ITER):
        if wp.abs(g - qc) <= g * CEL_TOL:
            break
        qc = 2.0 * wp.sqrt(kk)
        kk = em * qc
        g = kk / p
        c_new = c + s / p
        s = 2.0 * (s + c * g)
        c = c_new
        p = p + g
        g = em
        em = em + qc
    return (0.5 * PI / (em * (em + p))) * (s + c * em)


@wp.func
def loop_field_cyl(a: float, pref: float, rho: float, z: float):
    """Current loop (radius a, prefactor mu0 I/(pi a)) in cylindrical form.

    Returns (B_rho, B_z, dB_z/dz, dB_rho/dz, B_rho/rho); zeros on the wire itself.
    """
    r = rho / a
    t = z / a
    x0 = t * t + (1.0 + r) * (1.0 + r)
    kc2 = (t * t + (1.0 - r) * (1.0 - r)) / x0
    if kc2 <= 0.0:
        return 0.0, 0.0, 0.0, 0.0, 0.0
    m = 4.0 * r / x0
    kbs = elliptic_kbs(wp.sqrt(kc2))
    kk = kbs[0]
    bb = kbs[1]
    ss = kbs[2]
    x15 = x0 * wp.sqrt(x0)
    nn = kk - r * m * ss + (1.0 - r) * m * bb / kc2
    w = ss + bb / kc2
    q = m * w
    b_z = pref * nn / x15
    b_rho = pref * t * q / x15
    hoop = pref * t * w * 4.0 / (a * x0 * x15)
    dms = -ss - bb / (2.0 * kc2)
    dmb = bb / kc2 - m * ss / (2.0 * kc2) + m * bb / (kc2 * kc2)
    dn = bb / (2.0 * kc2) - r * dms + (1.0 - r) * dmb
    dq = dms + dmb
    d_zz = -pref * (2.0 * t / (x0 * x15)) * (m * dn + 1.5 * nn) / a
    d_zrho = pref / x15 * (q - (2.0 * t * t / x0) * (m * dq + 1.5 * q)) / a
    return b_rho, b_z, d_zz, d_zrho, hoop


@wp.func
def sheet_field_cyl_far(a: float, half_length: float, b0: float, rho: float, z: float):
    """Far-field sheet: 4-point Gauss-Legendre sum of loops, n I dz' each (same outputs as the exact form)."""
    b_rho = float(0.0)
    b_z = float(0.0)
    d_zz = float(0.0)
    d_zrho = float(0.0)
    hoop = float(0.0)
    for i in range(4):
        pref = b0 * half_length * GL4_W[i] / (PI * a)
        br, bz, dzz, dzr, hp = loop_field_cyl(a, pref, rho, z - half_length * GL4_X[i])
        b_rho += br
        b_z += bz
        d_zz += dzz
        d_zrho += dzr
        hoop += hp
    return b_rho, b_z, d_zz, d_zrho, hoop


@wp.func
def sheet_field_cyl(a: float, half_length: float, b0: float, rho: float, z: float, want_grad: bool):
    """Finite cylindrical current sheet (Derby & Olbert 2010), B0 = mu0 n I [T].

    Returns (B_rho, B_z, dB_z/dz, dB_rho/dz, B_rho/rho); the z-derivatives are the end-loop
    fields n I [B_loop(z + b) - B_loop(z - b)] (only when ``want_grad``).
    """
    if rho * rho + z * z > FAR_RATIO * FAR_RATIO * (a * a + half_length * half_length):
        return sheet_field_cyl_far(a, half_length, b0, rho, z)
    gam = (a - rho) / (a + rho)
    b_rho = float(0.0)
    b_z = float(0.0)
    hoop = float(0.0)
    for side in range(2):
        sign = 1.0
        zz = z + half_length
        if side == 1:
            sign = -1.0
            zz = z - half_length
        den2 = zz * zz + (a + rho) * (a + rho)
        den = wp.sqrt(den2)
        kc2 = (zz * zz + (a - rho) * (a - rho)) / den2
        if kc2 <= 0.0:
            return 0.0, 0.0, 0.0, 0.0, 0.0
        kc = wp.sqrt(kc2)
        ss = elliptic_kbs(kc)[2]
        alpha = a / den
        m = 4.0 * a * rho / den2
        b_rho += sign * alpha * m * ss
        hoop += sign * alpha * (4.0 * a / den2) * ss
        b_z += sign * (zz / den) * cel_general(kc, gam * gam, 1.0, gam)
    b_rho *= b0 / PI
    hoop *= b0 / PI
    b_z *= b0 / PI * a / (a + rho)
    d_zz = float(0.0)
    d_zrho = float(0.0)
    if want_grad:
        pref = b0 / (PI * a)
        br_p, bz_p, _d0, _d1, _h0 = loop_field_cyl(a, pref, rho, z + half_length)
        br_m, bz_m, _d2, _d3, _h1 = loop_field_cyl(a, pref, rho, z - half_length)
        d_zz = bz_p - bz_m
        d_zrho = br_p - br_m
    return b_rho, b_z, d_zz, d_zrho, hoop


@wp.func
def axisymmetric_split(rel: wp.vec3, axis: wp.vec3):
    """(z, rho, e_rho) of ``rel`` about a unit ``axis``; e_rho is any unit normal on the axis."""
    z = wp.dot(rel, axis)
    rvec = rel - z * axis
    rho = wp.length(rvec)
    e = wp.vec3(0.0)
    if rho > 0.0:
        e = rvec / rho
    return z, rho, e


@wp.func
def axisymmetric_to_world(
    axis: wp.vec3, e: wp.vec3, b_rho: float, b_z: float, d_zz: float, d_zrho: float, hoop: float
):
    """World B and G from cylindrical parts; dB_rho/drho = -dB_z/dz - B_rho/rho (div B = 0)."""
    b = b_rho * e + b_z * axis
    d_rr = -d_zz - hoop
    ee = wp.outer(e, e)
    nn = wp.outer(axis, axis)
    en = wp.outer(e, axis)
    g = d_rr * ee + hoop * (wp.identity(n=3, dtype=float) - nn - ee) + d_zrho * (en + wp.transpose(en)) + d_zz * nn
    return b, g


@wp.func
def dipole_field_gradient(center: wp.vec3, moment: wp.vec3, x: wp.vec3):
    """Point dipole [A·m²]: B = mu0/(4 pi r^3)(3(m·r̂)r̂ - m) and its (symmetric, traceless) gradient."""
    r = x - center
    r2 = wp.dot(r, r)
    if r2 <= 0.0:
        return wp.vec3(0.0), wp.mat33(0.0)
    inv_r2 = 1.0 / r2
    inv_r3 = inv_r2 / wp.sqrt(r2)
    mr = wp.dot(moment, r)
    b = MU_0_OVER_4PI * inv_r3 * (3.0 * mr * inv_r2 * r - moment)
    c = 3.0 * MU_0_OVER_4PI * inv_r3 * inv_r2
    g = c * (
        wp.outer(moment, r)
        + wp.outer(r, moment)
        + mr * wp.identity(n=3, dtype=float)
        - 5.0 * mr * inv_r2 * wp.outer(r, r)
    )
    return b, g


@wp.func
def wire_field_gradient(start: wp.vec3, end: wp.vec3, current: float, x: wp.vec3):
    """Finite straight wire (Hanson & Hirshman 2002) with a cancellation-free R_i + R_f - L."""
    lvec = end - start
    length = wp.length(lvec)
    u = lvec / length
    r1 = x - start
    r2 = x - end
    ri = wp.length(r1)
    rf = wp.length(r2)
    cr = wp.cross(u, r1)
    d2 = wp.dot(cr, cr)
    si = wp.dot(r1, u)
    sf = -wp.dot(r2, u)
    pi_ = ri - si
    if si > 0.0:
        pi_ = d2 / (ri + si)
    pf_ = rf - sf
    if sf > 0.0:
        pf_ = d2 / (rf + sf)
    delta = pi_ + pf_
    if delta <= 0.0 or ri <= 0.0 or rf <= 0.0:
        return wp.vec3(0.0), wp.mat33(0.0)
    ssum = ri + rf
    f = 2.0 * length * ssum / (ri * rf * (ssum + length) * delta)
    k = MU_0_OVER_4PI * current
    b = k * f * cr
    common = 2.0 * ssum / ((ssum + length) * delta)
    dfi = -f * (rf / (ssum * ri) + common)
    dff = -f * (ri / (ssum * rf) + common)
    gradf = (dfi / ri) * r1 + (dff / rf) * r2
    ux = wp.skew(u)
    g = k * (f * ux + wp.outer(cr, gradf))
    return b, g


@wp.func
def _stable_v_plus_r(v: float, r: float, uw2: float):
    if v >= 0.0:
        return v + r
    return uw2 / (r - v)


@wp.func
def cuboid_core_z(p: wp.vec3, half: wp.vec3):
    """Box with unit z-polarization, local frame: returns (B/J_z, G/J_z); see warpmag.fields."""
    sx = 1.0
    sy = 1.0
    sz = 1.0
    if p[0] < 0.0:
        sx = -1.0
    if p[1] < 0.0:
        sy = -1.0
    if p[2] < 0.0:
        sz = -1.0
    x = wp.abs(p[0])
    y = wp.abs(p[1])
    z = wp.abs(p[2])
    hx = float(0.0)
    hy = float(0.0)
    hz = float(0.0)
    gxx = float(0.0)
    gyy = float(0.0)
    gxy = float(0.0)
    gxz = float(0.0)
    gyz = float(0.0)
    for corner in range(8):
        sigma = 1.0
        z0 = half[2]
        if corner >= 4:
            sigma = -1.0
            z0 = -half[2]
        su = -1.0
        if (corner & 1) == 1:
            su = 1.0
        sv = -1.0
        if (corner & 2) == 2:
            sv = 1.0
        u = x + su * half[0]
        v = y + sv * half[1]
        w = z - z0
        s = sigma * su * sv
        ww = w * w
        r = wp.sqrt(u * u + v * v + ww)
        qv = _stable_v_plus_r(v, r, u * u + ww)
        qu = _stable_v_plus_r(u, r, v * v + ww)
        wsgn = 1.0
        if w < 0.0:
            wsgn = -1.0
        hz += s * wp.atan2(u * v * wsgn, wp.abs(w) * r)
        if qv > 0.0 and qu > 0.0 and r > 0.0:
            hx -= s * wp.log(qv)
            hy -= s * wp.log(qu)
            rqv = 1.0 / (r * qv)
            rqu = 1.0 / (r * qu)
            gxx -= s * u * rqv
            gyy -= s * v * rqu
            gxy -= s / r
            gxz -= s * w * rqv
            gyz -= s * w * rqu
    c = 1.0 / (4.0 * PI)
    h = c * wp.vec3(sz * sx * hx, sz * sy * hy, hz)
    if x < half[0] and y < half[1] and z < half[2]:
        h = h + wp.vec3(0.0, 0.0, 1.0)
    # G(r) = s_z S G(S r) S, S = diag(sx, sy, sz)
    g = c * wp.mat33(
        sz * gxx, sz * sx * sy * gxy, sx * gxz,
        sz * sx * sy * gxy, sz * gyy, sy * gyz,
        sx * gxz, sy * gyz, -sz * (gxx + gyy),
    )  # fmt: skip
    return h, g


@wp.func
def cuboid_field_gradient_far(half: wp.vec3, pol: wp.vec3, loc: wp.vec3):
    """Far-field cuboid (local frame): 4x4x4 Gauss-Legendre point dipoles of moment M dV each."""
    b = wp.vec3(0.0)
    g = wp.mat33(0.0)
    m0 = pol * (half[0] * half[1] * half[2] / MU_0)  # M * (volume / 8) [A·m²]
    # one loop of 64 nodes: Warp unrolls constant ranges of up to 16 iterations, and three nested
    # loops of 4 put 64 inlined copies of the dipole into every kernel that holds a cuboid
    for n in range(GL4_NODES):
        i = n // 16
        j = (n // 4) % 4
        k = n % 4
        node = wp.vec3(half[0] * GL4_X[i], half[1] * GL4_X[j], half[2] * GL4_X[k])
        bi, gi = dipole_field_gradient(node, m0 * (GL4_W[i] * GL4_W[j] * GL4_W[k]), loc)
        b += bi
        g += gi
    return b, g


@wp.func
def cuboid_field_gradient(center: wp.vec3, q: wp.quat, half: wp.vec3, pol: wp.vec3, x: wp.vec3, want_grad: bool):
    """Uniformly magnetised cuboid, polarization ``pol`` [T] in its body frame."""
    loc = wp.quat_rotate_inv(q, x - center)
    b = wp.vec3(0.0)
    g = wp.mat33(0.0)
    if wp.dot(loc, loc) > FAR_RATIO * FAR_RATIO * wp.dot(half, half):
        b, g = cuboid_field_gradient_far(half, pol, loc)
        rot = wp.quat_to_matrix(q)
        return wp.quat_rotate(q, b), rot * g * wp.transpose(rot)
    # a runtime trip count: unrolled, the three polarization components put three inlined copies
    # of the eight-corner core into the kernel (255 registers and spills on sm_90)
    components = int(3)
    for k in range(components):
        j = pol[k]
        if j != 0.0:
            # perm matrix P: world-local index perm[i] <- core index i (perm = (k+1, k+2, k) mod 3)
            pm = wp.identity(n=3, dtype=float)
            if k == 0:
                pm = wp.mat33(0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0)
            elif k == 1:
                pm = wp.mat33(0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0)
            pt = wp.transpose(pm)
            hc, gc = cuboid_core_z(pt * loc, pt * half)
            b += j * (pm * hc)
            if want_grad:
                g += j * (pm * gc * pt)
    rot = wp.quat_to_matrix(q)
    return wp.quat_rotate(q, b), rot * g * wp.transpose(rot)


@wp.func
def sphere_field_gradient(center: wp.vec3, pol: wp.vec3, radius: float, x: wp.vec3):
    """Uniformly magnetised sphere, polarization ``pol`` = mu0 M [T]: B = 2/3 J and G = 0 inside
    (r < R); outside, the point dipole of moment m = J (4/3 pi R^3) / mu0 = J R^3 / (3 mu0/(4 pi))."""
    r = x - center
    if wp.dot(r, r) < radius * radius:
        return (2.0 / 3.0) * pol, wp.mat33(0.0)
    return dipole_field_gradient(center, pol * (radius * radius * radius / (3.0 * MU_0_OVER_4PI)), x)


ALL_KINDS = (KIND_UNIFORM, KIND_DIPOLE, KIND_WIRE, KIND_LOOP, KIND_SHEET, KIND_CUBOID, KIND_SPHERE)
"""Every ``KIND_*`` code."""


@functools.cache
def source_dispatch(kinds: tuple):
    """``source_field_gradient(kind, data, i, x, want_grad)`` compiled for the source kinds in
    ``kinds`` only (a sorted tuple of ``KIND_*`` codes): the branches of the others are not
    generated, so a scene's field kernel carries no code, registers or spills of kinds it lacks."""
    has = frozenset(kinds)

    @wp.func
    def source_field_gradient(kind: int, data: wp.array[wp.float32], i: int, x: wp.vec3, want_grad: bool):
        """B [T] and G [T/m] of source ``i`` at ``x`` [m]; G is zero when not ``want_grad`` (except cheap kinds)."""
        base = i * SOURCE_STRIDE
        if wp.static(KIND_UNIFORM in has):
            if kind == KIND_UNIFORM:
                return _rec3(data, base, 0), wp.mat33(0.0)
        if wp.static(KIND_DIPOLE in has):
            if kind == KIND_DIPOLE:
                return dipole_field_gradient(_rec3(data, base, 0), _rec3(data, base, 3), x)
        if wp.static(KIND_WIRE in has):
            if kind == KIND_WIRE:
                return wire_field_gradient(_rec3(data, base, 0), _rec3(data, base, 3), data[base + 6], x)
        if wp.static(KIND_LOOP in has):
            if kind == KIND_LOOP:
                a = data[base + 6]
                axis = _rec3(data, base, 3)
                z, rho, e = axisymmetric_split(x - _rec3(data, base, 0), axis)
                br, bz, dzz, dzr, hp = loop_field_cyl(a, MU_0 * data[base + 7] / (PI * a), rho, z)
                return axisymmetric_to_world(axis, e, br, bz, dzz, dzr, hp)
        if wp.static(KIND_SHEET in has):
            if kind == KIND_SHEET:
                axis = _rec3(data, base, 3)
                z, rho, e = axisymmetric_split(x - _rec3(data, base, 0), axis)
                br, bz, dzz, dzr, hp = sheet_field_cyl(data[base + 6], data[base + 7], data[base + 8], rho, z, want_grad)
                return axisymmetric_to_world(axis, e, br, bz, dzz, dzr, hp)
        if wp.static(KIND_CUBOID in has):
            if kind == KIND_CUBOID:
                q = wp.quat(data[base + 3], data[base + 4], data[base + 5], data[base + 6])
                return cuboid_field_gradient(_rec3(data, base, 0), q, _rec3(data, base, 7), _rec3(data, base, 10), x, want_grad)
        if wp.static(KIND_SPHERE in has):
            if kind == KIND_SPHERE:
                return sphere_field_gradient(_rec3(data, base, 0), _rec3(data, base, 3), data[base + 6], x)
        return wp.vec3(0.0), wp.mat33(0.0)

    return source_field_gradient


source_field_gradient = source_dispatch(ALL_KINDS)


@functools.cache
def field_and_gradient_sum(kinds: tuple):
    """``eval_field_and_gradient`` over the source kinds in ``kinds`` only (``source_dispatch``)."""
    dispatch = source_dispatch(kinds)

    @wp.func
    def eval_field_and_gradient(
        source_kind: wp.array[wp.int32], source_data: wp.array[wp.float32], source_count: int, x: wp.vec3
    ):
        """Total B [T] and G = dB/dx [T/m] of all sources at ``x`` [m]."""
        b = wp.vec3(0.0)
        g = wp.mat33(0.0)
        for i in range(source_count):
            bi, gi = dispatch(source_kind[i], source_data, i, x, True)
            b += bi
            g += gi
        return b, g

    return eval_field_and_gradient


eval_field_and_gradient = field_and_gradient_sum(ALL_KINDS)


@wp.func
def eval_field(source_kind: wp.array[wp.int32], source_data: wp.array[wp.float32], source_count: int, x: wp.vec3):
    """Total B [T] at ``x`` [m] (skips the gradient work of sheets and cuboids)."""
    b = wp.vec3(0.0)
    for i in range(source_count):
        bi, _gi = source_field_gradient(source_kind[i], source_data, i, x, False)
        b += bi
    return b


@wp.func
def eval_field_gradient(
    source_kind: wp.array[wp.int32], source_data: wp.array[wp.float32], source_count: int, x: wp.vec3
):
    """Total G = dB/dx [T/m] at ``x`` [m]."""
    _b, g = eval_field_and_gradient(source_kind, source_data, source_count, x)
    return g


def field_points_kernel(kinds=ALL_KINDS):
    """``eval_field_points`` for the source kinds in ``kinds`` only (any order, repeats allowed;
    see ``source_dispatch``); ``warpmag.fields.DeviceField.kernel`` is the one for its superposition."""
    return _field_points_kernel(tuple(sorted({int(k) for k in kinds})))


@functools.cache
def _field_points_kernel(kinds: tuple):
    field_and_gradient = field_and_gradient_sum(kinds)

    @wp.kernel(module="unique", enable_backward=False)
    def eval_field_points(
        # Control:
        source_kind: wp.array[wp.int32],
        source_data: wp.array[wp.float32],
        source_count: int,
        # Input:
        points: wp.array[wp.vec3],
        # Output:
        field_out: wp.array[wp.vec3],
        gradient_out: wp.array[wp.mat33],
    ):
        """B [T] and G [T/m] at each point [m]."""
        tid = wp.tid()
        b, g = field_and_gradient(source_kind, source_data, source_count, points[tid])
        field_out[tid] = b
        gradient_out[tid] = g

    return eval_field_points


eval_field_points = field_points_kernel(ALL_KINDS)
"""The field kernel for any mix of sources (what ``field_points_kernel`` specialises)."""


@wp.kernel(enable_backward=False)
def animate_source_records(
    # Control:
    key_source: wp.array[wp.int32],
    key_offset: wp.array[wp.int32],
    key_time: wp.array[wp.float64],
    key_record: wp.array[wp.float64],
    dt: wp.float64,
    # State in:
    clock: wp.array[wp.int32],
    # Control out:
    source_data: wp.array[wp.float32],
):
    """The records of the keyframed sources at the step on ``clock``: one thread per keyframed source.

    Source ``key_source[a]`` has the keyframes ``key_offset[a]`` to ``key_offset[a + 1] - 1`` (at
    least two), at the strictly increasing times ``key_time`` [s], each a whole record of
    ``SOURCE_STRIDE`` floats in ``key_record``. At t = clock dt its record is the linear
    interpolation of the two keyframes around t, in float64; before the first keyframe and after
    the last the record holds. A slot that two keyframes share is copied, not interpolated, so the
    static part of a record stays the float32 value of the static pack bit for bit.
    """
    a = wp.tid()
    t = wp.float64(clock[0]) * dt
    first = key_offset[a]
    last = key_offset[a + 1] - 1
    j = first
    w = wp.float64(0.0)
    if t >= key_time[last]:
        j = last - 1
        w = wp.float64(1.0)
    elif t > key_time[first]:
        while key_time[j + 1] <= t:
            j += 1
        w = (t - key_time[j]) / (key_time[j + 1] - key_time[j])
    base = key_source[a] * SOURCE_STRIDE
    r0 = j * SOURCE_STRIDE
    r1 = (j + 1) * SOURCE_STRIDE
    for s in range(SOURCE_STRIDE):
        v0 = key_record[r0 + s]
        v1 = key_record[r1 + s]
        v = v0
        if v1 != v0:
            v = (wp.float64(1.0) - w) * v0 + w * v1
        source_data[base + s] = wp.float32(v)
