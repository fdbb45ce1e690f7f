"""Close-range magnetic pair models (charge pair, softened dipole) and the ellipsoid force reference."""

import magpylib as magpy
import numpy as np
import pytest
import warp as wp

import warpmag.reference.magnets as mr
from warpmag.kernels import dipole as kd
from warpmag.kernels import dipole_charges as kc
from warpmag.particles import demag_factors

Q0 = np.array([0.0, 0.0, 0.0, 1.0])
M_ABS = 1.0e5  # [A/m]
B_SEMI = 1.0e-4  # [m]

# float64 closed forms against each other (Carlson R_D, focal line on graded Gauss panels,
# magpylib): measured 2e-16..3e-10 (magpylib 1.3e-10); 1e-7 leaves room for the line's panels.
CLOSED_FORM_RTOL = 1.0e-7
# Surface-charge quadrature of the field, 96x96 nodes, at normalised ellipsoidal radius >= 2
# (>= 1.5 for the sphere and the 5:2:1 body): measured max 9e-7 for 10:1 needles, <= 2e-9
# otherwise. Closer in it degrades fast (4e-3 at 1.5 for 10:1: the gap is then below the node
# spacing along the needle), which is why the force reference uses the closed-form field.
FIELD_QUAD_RTOL = 5.0e-6
# Reference force/torque (closed-form H_j): needles side by side / end to end converge to ~1e-14
# at 96x64 nodes, touching spheres match the point dipole to 5e-12, and the two one-sided
# integrals of a 5:2:1 / 8:1:0.8 pair at 1.3x contact agree to ~1e-15 at 192x128 (3e-8 at
# 96x64). 1e-9 is far above rounding, far below any model error.
REFERENCE_RTOL = 1.0e-9
# Double surface quadrature (64x64 nodes on j) at 1.5x contact distance vs the closed-form
# field: measured 4e-11 (degrades quickly closer in).
DOUBLE_QUAD_RTOL = 1.0e-6
# Warp float32 (cancellation-free differences; the pair force in float64 beyond 25 charge
# half-lengths, kernels/dipole_charges.py) vs float64 numpy on the same float32 inputs: measured
# max 1.0e-5 (force), 2.2e-6 (field) over 0.1-60 a (python benchmarks/bench_precision.py).
FLOAT32_RTOL = 2.0e-5
# The torque relative to its natural scale |m_i| (|B_j(x_i + d_i)| + |B_j(x_i - d_i)|) / 2 (m x B
# at i's charges): measured max 2.2e-5 relative to |tau| itself, where m_i is nearly along B_j
# (a cross product of nearly parallel vectors loses 1/sin of their angle in any precision), so
# that scale is what float32 is held to (measured max 1.3e-6 there).
# The gradient: its terms partially cancel to make it traceless; measured max 2.5e-5 relative
# to its norm at overlapping distances, 2e-6 beyond contact.
CHARGE_GRAD_RTOL = 1.0e-4
# Energy finite differences (float64, central, step 1e-6 |r|): truncation ~1e-10.
FD_RTOL = 1.0e-6
# Charge pair against the reference at r = 20 lengths (40 a), random orientations: measured max
# 4.4e-7 (the octupole is matched, the error is O((a/r)^4)); float32 output rounding ~1e-7.
FAR_REF_RTOL = 1.0e-5
# Charge pair against the point dipole far away, random orientations: measured max 2.35e-3 at
# 20 lengths and 4.9e-4 at 40 lengths. That is physics, not model error: the exact ellipsoid
# force deviates from the point dipole by the same amount (the octupole term, (l/r)^2 ~ 4e-4).
# So the brief's "within 1e-3 at 20 lengths" is asserted at 40 lengths, 3e-3 at 20.
FAR_DIPOLE_BOUND_20 = 3.0e-3
FAR_DIPOLE_BOUND_40 = 1.0e-3
# Relative force error of the charge pair at contact and at 1.5x contact, measured with
# benchmarks/bench_close_range.py (deterministic configurations; bound = measured + ~10 %).
# Point dipole for comparison: side 2b 26 (5:1) / 165 (10:1), end 2a 0.90 / 0.94,
# side 3b 9.8 / 56, end 3a 0.41 / 0.42.
CONTACT_BOUNDS = {
    # (aspect, configuration): (charge pair bound, point dipole lower bound)
    (5, "side 2b"): (0.25, 20.0),  # measured 0.229
    (10, "side 2b"): (0.95, 150.0),  # measured 0.863
    (5, "end 2a"): (0.59, 0.85),  # measured 0.536
    (10, "end 2a"): (0.78, 0.90),  # measured 0.705
    (5, "side 3b"): (0.072, 9.0),  # measured 0.0654
    (10, "side 3b"): (0.48, 50.0),  # measured 0.436
    (5, "end 3a"): (0.026, 0.38),  # measured 0.0229
    (10, "end 3a"): (0.028, 0.38),  # measured 0.0251
}
# A sphere's charge pair sits at the length floor 1e-3 R: model error 6.7 (1e-3 R / r)^2 < 2e-6
# at contact, plus float32 rounding.
SPHERE_RTOL = 1.0e-5


def _rel(a, b):
    return np.linalg.norm(np.asarray(a) - np.asarray(b), axis=-1) / np.linalg.norm(b, axis=-1)


def _needle(aspect):
    return np.array([aspect * B_SEMI, B_SEMI, B_SEMI])


def _exterior_points(rng, center, quat, axes, count, lo, hi):
    """Points at normalised ellipsoidal radius in [lo, hi] around the body, world frame."""
    d = rng.normal(size=(count, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = d * np.asarray(axes) * rng.uniform(lo, hi, (count, 1))
    return p @ mr.quat_to_matrix(quat).T + center


def _random_moments(rng, quats, axes, tilt=0.0):
    """Moments V M_ABS along each body's long axis (plus an optional random tilt) [A·m²]."""
    e = mr.quat_to_matrix(quats)[..., :, 0] + tilt * rng.normal(size=(len(quats), 3))
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    return mr.ellipsoid_volume(axes) * M_ABS * e


# ---------------------------------------------------------------------------------------------
# Reference: fields
# ---------------------------------------------------------------------------------------------


def test_sphere_field_is_point_dipole_and_matches_magpylib():
    """Check that a uniformly magnetised sphere's exterior field is its point dipole's (3 ways)."""
    rng = np.random.default_rng(42)
    radius, center = 1.0e-3, np.array([1e-4, -2e-4, 3e-4])
    m_vec = np.array([3e5, -1e5, 2e5])
    quat = mr.random_quaternions(rng, 1)[0]
    pts = _exterior_points(rng, center, quat, [radius] * 3, 40, 1.5, 5.0)
    h_dip = mr.point_dipole_field(pts, center[None], (mr.ellipsoid_volume([radius] * 3) * m_vec)[None])
    h_quad = mr.ellipsoid_field_quadrature(pts, center, quat, [radius] * 3, m_vec, 96, 96)
    h_closed = mr.ellipsoid_field_analytic(pts, center, quat, [radius] * 3, m_vec)
    sphere = magpy.magnet.Sphere(polarization=mr.MU0 * m_vec, diameter=2.0 * radius, position=center)
    h_magpy = sphere.getH(pts)
    assert np.max(_rel(h_quad, h_dip)) < FIELD_QUAD_RTOL
    assert np.max(_rel(h_closed, h_dip)) < CLOSED_FORM_RTOL
    assert np.max(_rel(h_magpy, h_dip)) < CLOSED_FORM_RTOL


def test_spheroid_field_closed_form_quadrature_and_focal_line_agree():
    """Check the prolate-spheroid exterior field three ways: Carlson form, surface charges, focal line."""
    rng = np.random.default_rng(42)
    center = np.array([2e-4, 0.0, -1e-4])
    m_vec = np.array([1e5, -4e4, 2e4])
    for aspect in (5, 10):
        axes = _needle(aspect)
        quat = mr.random_quaternions(rng, 1)[0]
        near = _exterior_points(rng, center, quat, axes, 30, 1.001, 1.5)
        far = _exterior_points(rng, center, quat, axes, 30, 2.0, 6.0)
        h_closed = mr.ellipsoid_field_analytic(np.vstack([near, far]), center, quat, axes, m_vec)
        h_line = mr.spheroid_field_line(np.vstack([near, far]), center, quat, axes, m_vec)
        assert np.max(_rel(h_line, h_closed)) < CLOSED_FORM_RTOL
        h_quad = mr.ellipsoid_field_quadrature(far, center, quat, axes, m_vec, 96, 96)
        assert np.max(_rel(h_quad, h_closed[30:])) < FIELD_QUAD_RTOL


def test_triaxial_field_quadrature_and_demagnetising_field():
    """Check the triaxial closed form against surface charges outside and -N M inside."""
    rng = np.random.default_rng(42)
    axes = np.array([5e-4, 2e-4, 1e-4])
    quat = mr.random_quaternions(rng, 1)[0]
    m_vec = np.array([1e5, 3e4, -5e4])
    pts = _exterior_points(rng, np.zeros(3), quat, axes, 30, 1.5, 5.0)
    h_quad = mr.ellipsoid_field_quadrature(pts, np.zeros(3), quat, axes, m_vec, 96, 96)
    h_closed = mr.ellipsoid_field_analytic(pts, np.zeros(3), quat, axes, m_vec)
    assert np.max(_rel(h_quad, h_closed)) < FIELD_QUAD_RTOL
    inside = _exterior_points(rng, np.zeros(3), quat, axes, 10, 0.0, 0.9)
    rot = mr.quat_to_matrix(quat)
    h_in_expected = -rot @ (demag_factors(axes) * (rot.T @ m_vec))  # uniform demagnetising field
    h_in = mr.ellipsoid_field_analytic(inside, np.zeros(3), quat, axes, m_vec)
    assert np.max(_rel(h_in, np.tile(h_in_expected, (10, 1)))) < CLOSED_FORM_RTOL


# ---------------------------------------------------------------------------------------------
# Reference: force and torque
# ---------------------------------------------------------------------------------------------


def test_touching_spheres_interact_as_point_dipoles():
    """Check the reference force and torque of two touching spheres equal the point-dipole ones."""
    rng = np.random.default_rng(42)
    r1, r2 = 1.0e-3, 0.6e-3
    for _ in range(3):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        ci, cj = np.zeros(3), -(r1 + r2) * n
        mi, mj = rng.normal(size=3) * M_ABS, rng.normal(size=3) * M_ABS
        qi, qj = mr.random_quaternions(rng, 2)
        f, t = mr.ellipsoid_pair_force_torque(ci, qi, [r1] * 3, mi, cj, qj, [r2] * 3, mj)
        fd, td = mr.point_dipole_force_torque(
            mr.ellipsoid_volume([r1] * 3) * mi, mr.ellipsoid_volume([r2] * 3) * mj, ci - cj
        )
        assert _rel(f, fd) < REFERENCE_RTOL
        assert _rel(t, td) < REFERENCE_RTOL


def test_reference_newton_third_law_and_torque_balance():
    """Check F_ij = -F_ji and tau_i + tau_j + r_ij x F_ij = 0 for triaxial bodies near contact."""
    rng = np.random.default_rng(42)
    ax_i, ax_j = np.array([5e-4, 2e-4, 1e-4]), np.array([8e-4, 1e-4, 0.8e-4])
    for _ in range(2):
        qi, qj = mr.random_quaternions(rng, 2)
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        r = 1.3 * mr.ellipsoid_contact_distance(n, qi, ax_i, qj, ax_j) * n
        mi, mj = rng.normal(size=3) * M_ABS, rng.normal(size=3) * M_ABS
        # two independent one-sided integrals (over i's surface, over j's surface)
        f_ij, t_i = mr.ellipsoid_pair_force_torque(r, qi, ax_i, mi, np.zeros(3), qj, ax_j, mj, 192, 128)
        f_ji, t_j = mr.ellipsoid_pair_force_torque(np.zeros(3), qj, ax_j, mj, r, qi, ax_i, mi, 192, 128)
        scale = np.linalg.norm(t_i) + np.linalg.norm(t_j) + np.linalg.norm(r) * np.linalg.norm(f_ij)
        assert np.linalg.norm(f_ij + f_ji) < REFERENCE_RTOL * np.linalg.norm(f_ij)
        assert np.linalg.norm(t_i + t_j + np.cross(r, f_ij)) < REFERENCE_RTOL * scale


def test_reference_matches_focal_lines_at_contact_and_is_converged():
    """Check the converged surface-charge force against the focal dipole lines at contact."""
    rng = np.random.default_rng(42)
    for aspect in (5, 10):
        axes = _needle(aspect)
        mv = np.array([M_ABS, 0.0, 0.0])
        qi, qj = mr.random_quaternions(rng, 2)
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        oriented = (mr.ellipsoid_contact_distance(n, qi, axes, qj, axes) * n, qi, qj)
        cases = [(np.array([0.0, 2 * axes[1], 0.0]), Q0, Q0), (np.array([2 * axes[0], 0.0, 0.0]), Q0, Q0), oriented]
        for r, q_i, q_j in cases:
            m_i, m_j = mr.quat_to_matrix(q_i) @ mv, mr.quat_to_matrix(q_j) @ mv
            f, t, change = mr.pair_force_torque_reference(r, q_i, axes, m_i, np.zeros(3), q_j, axes, m_j)
            fl, tl = mr.spheroid_pair_force_torque_line(r, q_i, axes, m_i, np.zeros(3), q_j, axes, m_j)
            assert change < REFERENCE_RTOL
            assert _rel(f, fl) < CLOSED_FORM_RTOL
            if np.linalg.norm(tl) > 1e-6 * np.linalg.norm(r) * np.linalg.norm(fl):
                assert _rel(t, tl) < CLOSED_FORM_RTOL


def test_reference_double_surface_quadrature_agrees():
    """Check the brief's double surface-charge quadrature against the closed-form inner field."""
    rng = np.random.default_rng(42)
    axes = _needle(5)
    qi, qj = mr.random_quaternions(rng, 2)
    n = rng.normal(size=3)
    n /= np.linalg.norm(n)
    r = 1.5 * mr.ellipsoid_contact_distance(n, qi, axes, qj, axes) * n
    mi, mj = mr.quat_to_matrix(qi)[:, 0] * M_ABS, mr.quat_to_matrix(qj)[:, 0] * M_ABS
    args = (r, qi, axes, mi, np.zeros(3), qj, axes, mj, 48, 32)
    f, t = mr.ellipsoid_pair_force_torque(*args)
    fq, tq = mr.ellipsoid_pair_force_torque(*args, field="quadrature", n_theta_j=64, n_phi_j=64)
    assert _rel(fq, f) < DOUBLE_QUAD_RTOL
    assert _rel(tq, t) < DOUBLE_QUAD_RTOL


def test_contact_distance():
    """Check the Perram-Wertheim contact distance: 2b side by side, 2a end to end, touching at random."""
    rng = np.random.default_rng(42)
    axes = np.array([5e-4, 2e-4, 1e-4])
    assert np.isclose(mr.ellipsoid_contact_distance([0, 1, 0], Q0, axes, Q0, axes), 2 * axes[1], rtol=1e-9)
    assert np.isclose(mr.ellipsoid_contact_distance([1, 0, 0], Q0, axes, Q0, axes), 2 * axes[0], rtol=1e-9)
    assert np.isclose(mr.ellipsoid_contact_distance([0, 0, 1], Q0, [1e-3] * 3, Q0, [3e-4] * 3), 1.3e-3, rtol=1e-9)
    for _ in range(3):
        qi, qj = mr.random_quaternions(rng, 2)
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        t = mr.ellipsoid_contact_distance(n, qi, axes, qj, axes)
        x, _ = mr.ellipsoid_surface_nodes(np.zeros(3), qi, axes, 400, 400)
        rj = mr.quat_to_matrix(qj)
        g = np.sum((((x - t * n) @ rj) / axes) ** 2, axis=1)  # j's shape function on i's surface
        assert abs(g.min() - 1.0) < 2e-3  # surface sampling at 400x400 resolves the touch point to ~1e-3


# ---------------------------------------------------------------------------------------------
# Warp funcs: charge pair and softened dipole against float64 numpy
# ---------------------------------------------------------------------------------------------


@wp.kernel
def _eval_charge_funcs(
    r: wp.array[wp.vec3],
    m_i: wp.array[wp.vec3],
    q_i: wp.array[wp.quat],
    axes_i: wp.array[wp.vec3],
    m_j: wp.array[wp.vec3],
    q_j: wp.array[wp.quat],
    axes_j: wp.array[wp.vec3],
    eps: float,
    r_soft: float,
    offset_out: wp.array[wp.vec3],
    energy_out: wp.array[float],
    field_out: wp.array[wp.vec3],
    grad_out: wp.array[wp.mat33],
    soft_field_out: wp.array[wp.vec3],
    soft_grad_out: wp.array[wp.mat33],
):
    k = wp.tid()
    d_i = kc.charge_pair_offset(m_i[k], q_i[k], axes_i[k])
    d_j = kc.charge_pair_offset(m_j[k], q_j[k], axes_j[k])
    offset_out[k] = d_i
    energy_out[k] = kc.charge_pair_energy(r[k], m_i[k], d_i, m_j[k], d_j, r_soft)
    field_out[k] = kc.charge_pair_field(m_j[k], d_j, r[k], r_soft)
    grad_out[k] = kc.charge_pair_field_gradient(m_j[k], d_j, r[k], r_soft)
    soft_field_out[k] = kc.softened_dipole_field(m_j[k], r[k], eps)
    soft_grad_out[k] = kc.softened_dipole_field_gradient(m_j[k], r[k], eps)


def _charge_funcs(r, mi, qi, axi, mj, qj, axj, eps, device, r_soft=0.0):
    n = len(r)
    axi, axj = np.broadcast_to(axi, (n, 3)), np.broadcast_to(axj, (n, 3))
    f32 = [np.ascontiguousarray(v, dtype=np.float32) for v in (r, mi, qi, axi, mj, qj, axj)]
    dts = (wp.vec3, wp.vec3, wp.quat, wp.vec3, wp.vec3, wp.quat, wp.vec3)
    ins = [wp.array(v, dtype=dt, device=device) for v, dt in zip(f32, dts)]
    outs = [
        wp.zeros(n, dtype=wp.vec3, device=device),
        wp.zeros(n, dtype=float, device=device),
        wp.zeros(n, dtype=wp.vec3, device=device),
        wp.zeros(n, dtype=wp.mat33, device=device),
        wp.zeros(n, dtype=wp.vec3, device=device),
        wp.zeros(n, dtype=wp.mat33, device=device),
    ]
    wp.launch(_eval_charge_funcs, dim=n, inputs=[*ins, float(eps), float(r_soft)], outputs=outs, device=device)
    return [o.numpy().astype(np.float64) for o in outs], [v.astype(np.float64) for v in f32]


def _random_pairs(rng, n, axes_i, axes_j, lo, hi, tilt=0.3):
    qi, qj = mr.random_quaternions(rng, n), mr.random_quaternions(rng, n)
    mi, mj = _random_moments(rng, qi, axes_i, tilt), _random_moments(rng, qj, axes_j, tilt)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t = np.array([mr.ellipsoid_contact_distance(d[k], qi[k], axes_i, qj[k], axes_j) for k in range(n)])
    r = d * (t * rng.uniform(lo, hi, n))[:, None]
    return r, qi, qj, mi, mj


def test_charge_pair_matches_float64_numpy(device):
    """Check charge-pair offset, force, torque, energy, field and gradient against float64 numpy."""
    rng = np.random.default_rng(42)
    axi, axj = _needle(5), np.array([6e-4, 1.5e-4, 1e-4])
    r, qi, qj, mi, mj = _random_pairs(rng, 64, axi, axj, 1.0, 20.0)
    (d_w, e_w, b_w, g_w, _, _), (r, mi, qi, _, mj, qj, _) = _charge_funcs(r, mi, qi, axi, mj, qj, axj, 0.0, device)
    d_i = mr.charge_pair_offset_np(mi, qi, axi)
    d_j = mr.charge_pair_offset_np(mj, qj, axj)
    # prolate needle magnetised along its axis: l = sqrt(3 (a² - b²)/5) (derivation in the doc)
    d_axis = mr.charge_pair_offset_np(mr.quat_to_matrix(qi)[:, :, 0], qi, axi)
    np.testing.assert_allclose(np.linalg.norm(d_axis, axis=1), np.sqrt(0.6 * (axi[0] ** 2 - axi[1] ** 2)), rtol=1e-12)
    np.testing.assert_allclose(d_w, d_i, rtol=0, atol=FLOAT32_RTOL * axi[0])
    f_w, t_w = mr.charge_pair_forces(r, qi, axi, mi, np.zeros_like(r), qj, axj, mj, device=device)
    # the simulation's pair force smears the charges over rho_i + rho_j (kernels/dipole_charges.py)
    r_soft = 0.5 * (axi.min() + axj.min())
    f_np, t_np = mr.charge_pair_force_torque_np(r, mi, d_i, mj, d_j, r_soft)
    assert np.max(_rel(f_w, f_np)) < FLOAT32_RTOL
    assert np.max(_rel(t_w, t_np)) < FLOAT32_RTOL
    e_np = mr.charge_pair_energy_np(r, mi, d_i, mj, d_j)
    np.testing.assert_allclose(e_w, e_np, rtol=FLOAT32_RTOL, atol=0.0)  # float64 inside, float32 out
    # F = -dU/dr_ij (energy differences in float64 numpy)
    h = 1e-6 * np.linalg.norm(r, axis=1)
    grad = np.stack(
        [
            (
                mr.charge_pair_energy_np(r + h[:, None] * e, mi, d_i, mj, d_j)
                - mr.charge_pair_energy_np(r - h[:, None] * e, mi, d_i, mj, d_j)
            )
            / (2 * h)
            for e in np.eye(3)
        ],
        -1,
    )
    assert np.max(_rel(-grad, f_np)) < FD_RTOL
    b_np = mr.charge_pair_field_np(mj, d_j, r)
    assert np.max(_rel(b_w, b_np)) < FLOAT32_RTOL
    g_fd = np.stack(
        [
            (mr.charge_pair_field_np(mj, d_j, r + h[:, None] * e) - mr.charge_pair_field_np(mj, d_j, r - h[:, None] * e))
            / (2 * h[:, None])
            for e in np.eye(3)
        ],
        -1,
    )
    g_scale = np.linalg.norm(g_fd, axis=(1, 2))
    assert np.max(np.linalg.norm(g_w - g_fd, axis=(1, 2)) / g_scale) < FLOAT32_RTOL
    assert np.max(np.abs(np.trace(g_w, axis1=1, axis2=2)) / g_scale) < FLOAT32_RTOL
    # the force on i's charges in j's field: F = sum_s s Q_i B_j(r + s d_i)
    q_i = np.linalg.norm(mi, axis=1) / (2 * np.linalg.norm(d_i, axis=1))
    f_field = q_i[:, None] * (mr.charge_pair_field_np(mj, d_j, r + d_i) - mr.charge_pair_field_np(mj, d_j, r - d_i))
    assert np.max(_rel(f_field, f_np)) < 1e-12


def test_softened_dipole_matches_float64_numpy(device):
    """Check the softened dipole against numpy, -grad U, and the point dipole at eps = 0."""
    rng = np.random.default_rng(42)
    axes = _needle(5)
    r, qi, qj, mi, mj = _random_pairs(rng, 64, axes, axes, 1.0, 10.0)
    eps = 0.7 * axes[0]
    (_, _, _, _, b_w, g_w), (r, mi, qi, _, mj, qj, _) = _charge_funcs(r, mi, qi, axes, mj, qj, axes, eps, device)
    l_i = np.linalg.norm(mr.charge_pair_offset_np(mi, qi, axes), axis=1)
    l_j = np.linalg.norm(mr.charge_pair_offset_np(mj, qj, axes), axis=1)
    kappa = 0.75
    f_w, t_w = mr.pair_model_forces("softened_dipole", r, qi, axes, mi, np.zeros_like(r), qj, axes, mj, kappa, device)
    f_np, t_np = mr.softened_dipole_force_torque_np(mi, mj, r, kappa * np.sqrt(l_i**2 + l_j**2))
    assert np.max(_rel(f_w, f_np)) < FLOAT32_RTOL
    assert np.max(_rel(t_w, t_np)) < FLOAT32_RTOL

    def energy(rr):
        s2 = np.sum(rr * rr, -1) + eps**2
        return 1e-7 * (np.sum(mi * mj, -1) / s2**1.5 - 3 * np.sum(mi * rr, -1) * np.sum(mj * rr, -1) / s2**2.5)

    h = 1e-6 * np.linalg.norm(r, axis=1)
    grad = np.stack([(energy(r + h[:, None] * e) - energy(r - h[:, None] * e)) / (2 * h) for e in np.eye(3)], -1)
    f_eps, _ = mr.softened_dipole_force_torque_np(mi, mj, r, np.full(len(r), eps))
    assert np.max(_rel(-grad, f_eps)) < FD_RTOL
    # field: B_soft = -dU/dm_i, gradient = d B_soft / dr (float64 differences)
    b_np = 1e-7 * (3 * np.sum(mj * r, -1)[:, None] * r / (np.sum(r * r, -1) + eps**2)[:, None] ** 2.5
                   - mj / (np.sum(r * r, -1) + eps**2)[:, None] ** 1.5)
    assert np.max(_rel(b_w, b_np)) < FLOAT32_RTOL
    f_zero, t_zero = mr.pair_model_forces("softened_dipole", r, qi, axes, mi, np.zeros_like(r), qj, axes, mj, 0.0, device)
    f_pd, t_pd = mr.pair_model_forces("point_dipole", r, qi, axes, mi, np.zeros_like(r), qj, axes, mj, 0.0, device)
    f_ref, t_ref = mr.point_dipole_force_torque(mi, mj, r)
    assert np.max(_rel(f_zero, f_ref)) < FLOAT32_RTOL and np.max(_rel(f_pd, f_ref)) < FLOAT32_RTOL
    assert np.max(_rel(t_zero, t_ref)) < FLOAT32_RTOL and np.max(_rel(t_pd, t_ref)) < FLOAT32_RTOL
    assert kd.MU0_OVER_4PI == kc.MU0_OVER_4PI


@pytest.mark.parametrize("model", ["charge_pair", "softened_dipole"])
def test_newton_third_law_and_torque_balance(device, model):
    """Check F_ji = -F_ij and tau_i + tau_j + r_ij x F_ij = 0 for the pair models (to rounding)."""
    rng = np.random.default_rng(42)
    axi, axj = _needle(10), np.array([4e-4, 1.5e-4, 1e-4])
    r, qi, qj, mi, mj = _random_pairs(rng, 128, axi, axj, 1.0, 5.0)
    z = np.zeros_like(r)
    f_ij, t_i = mr.pair_model_forces(model, r, qi, axi, mi, z, qj, axj, mj, 0.75, device)
    f_ji, t_j = mr.pair_model_forces(model, z, qj, axj, mj, r, qi, axi, mi, 0.75, device)
    f_scale = np.linalg.norm(f_ij, axis=1)
    assert np.max(np.linalg.norm(f_ij + f_ji, axis=1) / f_scale) < FLOAT32_RTOL
    scale = np.linalg.norm(t_i, axis=1) + np.linalg.norm(t_j, axis=1) + np.linalg.norm(r, axis=1) * f_scale
    assert np.max(np.linalg.norm(t_i + t_j + np.cross(r, f_ij), axis=1) / scale) < FLOAT32_RTOL


# ---------------------------------------------------------------------------------------------
# Charge pair against the ellipsoid reference
# ---------------------------------------------------------------------------------------------


def test_charge_pair_half_length_matches_octupole():
    """Check l² = 3 (a² - b²)/5 cancels the spheroid's octupole: field error falls as r^-4 relative."""
    rng = np.random.default_rng(42)
    axes = _needle(10)
    m = mr.ellipsoid_volume(axes) * M_ABS * np.array([1.0, 0.0, 0.0])
    d_opt = mr.charge_pair_offset_np(m, Q0, axes)
    n = rng.normal(size=(20, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    errs = {}
    for rr in (20.0, 40.0):
        x = rr * axes[0] * n
        b_ref = mr.MU0 * mr.ellipsoid_field_analytic(x, np.zeros(3), Q0, axes, m / mr.ellipsoid_volume(axes))
        for name, d in (("opt", d_opt), ("half", 0.5 * d_opt), ("tip", d_opt / np.linalg.norm(d_opt) * axes[0])):
            errs[name, rr] = np.max(_rel(mr.charge_pair_field_np(m, d, x), b_ref))
        errs["dip", rr] = np.max(_rel(mr.MU0 * mr.point_dipole_field(x, np.zeros((1, 3)), m[None]), b_ref))
    # doubling r: the matched pair's error drops ~16x (O(r^-4)), the others' ~4x (O(r^-2))
    assert errs["opt", 20.0] / errs["opt", 40.0] > 12.0
    for name in ("half", "tip", "dip"):
        assert 3.0 < errs[name, 20.0] / errs[name, 40.0] < 5.0
        assert errs["opt", 20.0] < 0.05 * errs[name, 20.0]


def _contact_case(aspect, name):
    axes = _needle(aspect)
    kind, k = name.split()
    k = float(k[:-1])
    r = np.array([0.0, k * axes[1], 0.0]) if kind == "side" else np.array([k * axes[0], 0.0, 0.0])
    return axes, r


def test_charge_pair_beats_point_dipole_near_contact(device):
    """Check the charge-pair force error side by side and end to end at 1x and 1.5x contact."""
    for (aspect, name), (bound_cp, bound_dip) in CONTACT_BOUNDS.items():
        axes, r = _contact_case(aspect, name)
        mv = np.array([M_ABS, 0.0, 0.0])
        m = mr.ellipsoid_volume(axes) * mv
        f_ref, _ = mr.ellipsoid_pair_force_torque(r, Q0, axes, mv, np.zeros(3), Q0, axes, mv)
        f_cp, _ = mr.charge_pair_forces(r, Q0, axes, m, np.zeros(3), Q0, axes, m, device=device)
        f_pd, _ = mr.pair_model_forces("point_dipole", r, Q0, axes, m, np.zeros(3), Q0, axes, m, device=device)
        assert _rel(f_cp[0], f_ref) < bound_cp, (aspect, name)
        assert _rel(f_pd[0], f_ref) > bound_dip, (aspect, name)


def test_charge_pair_far_limit(device):
    """Check the charge pair matches the reference at 20 lengths and tends to the point dipole."""
    rng = np.random.default_rng(42)
    for aspect in (5, 10):
        axes = _needle(aspect)
        vol = mr.ellipsoid_volume(axes)
        for lengths, bound in ((20.0, FAR_DIPOLE_BOUND_20), (40.0, FAR_DIPOLE_BOUND_40)):
            qi, qj = mr.random_quaternions(rng, 6), mr.random_quaternions(rng, 6)
            mi, mj = _random_moments(rng, qi, axes), _random_moments(rng, qj, axes)
            n = rng.normal(size=(6, 3))
            n /= np.linalg.norm(n, axis=1, keepdims=True)
            r = lengths * 2.0 * axes[0] * n
            f_cp, t_cp = mr.charge_pair_forces(r, qi, axes, mi, np.zeros_like(r), qj, axes, mj, device=device)
            f_pd, _ = mr.point_dipole_force_torque(mi, mj, r)
            assert np.max(_rel(f_cp, f_pd)) < bound
            if lengths == 20.0:
                for k in range(6):
                    f_ref, t_ref = mr.ellipsoid_pair_force_torque(
                        r[k], qi[k], axes, mi[k] / vol, np.zeros(3), qj[k], axes, mj[k] / vol, 48, 32
                    )
                    assert _rel(f_cp[k], f_ref) < FAR_REF_RTOL
                    assert _rel(t_cp[k], t_ref) < FAR_REF_RTOL


def test_charge_pair_sphere_limit(device):
    """Check a sphere's charge pair (length floor) reproduces the point dipole at contact."""
    rng = np.random.default_rng(42)
    axes = np.array([1e-3] * 3)
    qi, qj = mr.random_quaternions(rng, 16), mr.random_quaternions(rng, 16)
    mi, mj = rng.normal(size=(16, 3)) * 1e-4, rng.normal(size=(16, 3)) * 1e-4
    n = rng.normal(size=(16, 3))
    r = 2e-3 * rng.uniform(1.0, 3.0, (16, 1)) * n / np.linalg.norm(n, axis=1, keepdims=True)
    f_cp, t_cp = mr.charge_pair_forces(r, qi, axes, mi, np.zeros_like(r), qj, axes, mj, device=device)
    f_pd, t_pd = mr.point_dipole_force_torque(mi, mj, r)
    assert np.max(_rel(f_cp, f_pd)) < SPHERE_RTOL
    assert np.max(_rel(t_cp, t_pd)) < SPHERE_RTOL


def test_smeared_charges_bound_the_force_and_stay_a_potential(device):
    """Smeared charges: exact outside r_soft, bounded inside, F = -dU/dr everywhere (deep overlaps too)."""
    rng = np.random.default_rng(7)
    axi, axj = _needle(5), np.array([6e-4, 1.5e-4, 1e-4])
    r_soft = 0.5 * (axi.min() + axj.min())
    # 0.05-1.5 x the contact distance: most pairs overlap deeply, some charges coincide closely
    r, qi, qj, mi, mj = _random_pairs(rng, 400, axi, axj, 0.02, 1.2, tilt=1.0)
    (_, e_w, b_w, _, _, _), (r, mi, qi, _, mj, qj, _) = _charge_funcs(r, mi, qi, axi, mj, qj, axj, 0.0, device, r_soft=r_soft)
    d_i, d_j = mr.charge_pair_offset_np(mi, qi, axi), mr.charge_pair_offset_np(mj, qj, axj)
    p_min = np.min([np.linalg.norm(r + s * d_i - t * d_j, axis=1) for s in (1, -1) for t in (1, -1)], axis=0)
    inside = p_min < r_soft
    assert inside.sum() > 20 and (~inside).sum() > 20  # both regimes sampled
    f_s, _ = mr.charge_pair_force_torque_np(r, mi, d_i, mj, d_j, r_soft)
    f_p, _ = mr.charge_pair_force_torque_np(r, mi, d_i, mj, d_j)
    np.testing.assert_array_equal(f_s[~inside], f_p[~inside])  # no charge within r_soft: unchanged
    q_i = np.linalg.norm(mi, axis=1) / (2 * np.linalg.norm(d_i, axis=1))
    q_j = np.linalg.norm(mj, axis=1) / (2 * np.linalg.norm(d_j, axis=1))
    bound = 4 * 1e-7 * q_i * q_j / r_soft**2  # four charge terms, each at most k Q Q / r_soft^2
    assert np.all(np.linalg.norm(f_s, axis=1) <= bound * (1 + 1e-12))
    # where charges nearly coincide the point-charge force is far larger than the smeared one
    ratio = np.linalg.norm(f_p[inside], axis=1) / (np.linalg.norm(f_s[inside], axis=1) + 1e-300)
    assert ratio.max() > 5.0, ratio.max()
    # still a potential: F = -dU/dr (float64 differences), the device energy equals numpy's
    h = 1e-7 * r_soft
    grad = np.stack([(mr.charge_pair_energy_np(r + h * e, mi, d_i, mj, d_j, r_soft) - mr.charge_pair_energy_np(r - h * e, mi, d_i, mj, d_j, r_soft)) / (2 * h) for e in np.eye(3)], -1)
    np.testing.assert_allclose(-grad, f_s, rtol=1e-5, atol=1e-5 * np.abs(f_s).max())
    np.testing.assert_allclose(e_w, mr.charge_pair_energy_np(r, mi, d_i, mj, d_j, r_soft), rtol=FLOAT32_RTOL, atol=1e-6 * np.abs(e_w).max())
    np.testing.assert_allclose(b_w, mr.charge_pair_field_np(mj, d_j, r, r_soft), rtol=FLOAT32_RTOL, atol=1e-6 * np.abs(b_w).max())


@wp.kernel
def _eval_charge_precision(
    r: wp.array[wp.vec3],
    m_i: wp.array[wp.vec3],
    d_i: wp.array[wp.vec3],
    m_j: wp.array[wp.vec3],
    d_j: wp.array[wp.vec3],
    r_soft: float,
    force_out: wp.array[wp.vec3],
    torque_out: wp.array[wp.vec3],
    field_out: wp.array[wp.vec3],
    grad_out: wp.array[wp.mat33],
    grad64_out: wp.array[wp.mat33],
):
    k = wp.tid()
    f, t = kc.charge_pair_interaction(r[k], m_i[k], d_i[k], m_j[k], d_j[k], r_soft)
    force_out[k] = f
    torque_out[k] = t
    field_out[k] = kc.charge_pair_field(m_j[k], d_j[k], r[k], r_soft)
    grad_out[k] = kc.charge_pair_field_gradient(m_j[k], d_j[k], r[k], r_soft)
    grad64_out[k] = kc.charge_pair_field_gradient_f64(m_j[k], d_j[k], r[k], r_soft)


@pytest.mark.parametrize(
    "axes_i, axes_j, tilt",
    [
        (_needle(5), _needle(5), 0.3),
        (_needle(10), np.array([6e-4, 1.5e-4, 1e-4]), 0.3),
        (_needle(5), _needle(5), 3.0),  # moments far off the long axes: l near or at its floor
        (np.array([1e-4] * 3), np.array([1e-4] * 3), 1.0),  # spheres: l at the floor
        (np.array([3e-4, 2e-4, 1e-4]), np.array([3e-4, 2e-4, 1e-4]), 1.0),
    ],
    ids=["needles-5", "needles-10-6", "off-axis", "spheres", "triaxial"],
)
def test_charge_pair_float32_matches_float64(device, axes_i, axes_j, tilt):
    """Field, gradient, force and torque of the float32 charge pair match float64 from overlap to 60 a."""
    rng = np.random.default_rng(17)
    n = 600
    qi, qj = mr.random_quaternions(rng, n), mr.random_quaternions(rng, n)
    mi = 1e-6 * (mr.quat_to_matrix(qi)[:, :, 0] + tilt * rng.normal(size=(n, 3)))
    mj = 1e-6 * (mr.quat_to_matrix(qj)[:, :, 0] + tilt * rng.normal(size=(n, 3)))
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    r = u * (2 * axes_i[0] * np.exp(rng.uniform(np.log(0.05), np.log(30.0), n)))[:, None]
    d_i, d_j = mr.charge_pair_offset_np(mi, qi, axes_i), mr.charge_pair_offset_np(mj, qj, axes_j)
    r_soft = float(np.float32(0.5 * (axes_i.min() + axes_j.min())))
    f32 = [np.ascontiguousarray(v, dtype=np.float32) for v in (r, mi, d_i, mj, d_j)]
    ins = [wp.array(v, dtype=wp.vec3, device=device) for v in f32]
    outs = [wp.zeros(n, dtype=wp.vec3, device=device) for _ in range(3)] + [wp.zeros(n, dtype=wp.mat33, device=device) for _ in range(2)]
    wp.launch(_eval_charge_precision, dim=n, inputs=[*ins, r_soft], outputs=outs, device=device)
    f_w, t_w, b_w, g_w, g64 = (o.numpy().astype(np.float64) for o in outs)
    r, mi, d_i, mj, d_j = (v.astype(np.float64) for v in f32)
    f_np, t_np = mr.charge_pair_force_torque_np(r, mi, d_i, mj, d_j, r_soft)
    b_np = mr.charge_pair_field_np(mj, d_j, r, r_soft)
    ok = np.linalg.norm(f_np, axis=1) > 1e-9 * np.linalg.norm(f_np, axis=1).max()  # skip exact zeros (smeared, coincident)
    assert np.max(_rel(f_w[ok], f_np[ok])) < FLOAT32_RTOL
    assert np.max(_rel(b_w, b_np)) < FLOAT32_RTOL
    b_at_charges = [np.linalg.norm(mr.charge_pair_field_np(mj, d_j, r + s * d_i, r_soft), axis=1) for s in (1.0, -1.0)]
    t_scale = 0.5 * np.linalg.norm(mi, axis=1) * (b_at_charges[0] + b_at_charges[1])
    assert np.max(np.linalg.norm(t_w - t_np, axis=1)[ok] / t_scale[ok]) < FLOAT32_RTOL
    g_scale = np.linalg.norm(g64, axis=(1, 2))
    inside = g_scale == 0.0  # both of j's charges inside the smearing ball around x_i: exactly zero
    np.testing.assert_array_equal(g_w[inside], 0.0)
    assert np.max(np.linalg.norm(g_w - g64, axis=(1, 2))[~inside] / g_scale[~inside]) < CHARGE_GRAD_RTOL
    # which pairs the float32 force took: needles with moments along their axes nearly all
    # within reach, spheres none (their l sits at the floor, 1e-3 a)
    l_min = np.minimum(np.linalg.norm(d_i, axis=1), np.linalg.norm(d_j, axis=1))
    share = np.mean(np.linalg.norm(r, axis=1) <= float(kc.CHARGE_F32_REACH) * l_min)
    if tilt < 1.0:
        assert share > 0.5
    if axes_i[0] == axes_i[2]:
        assert share == 0.0
