"""Particle-particle contact forces: hash-grid broad phase, exact narrow phase, shared contact law.

Each thread i gathers the contacts of particle i with every neighbour j found in the hash grid
(no atomics: a run repeats bit for bit). The pair (i, j) is evaluated by
``warpmag.kernels.ellipsoid.ellipsoid_contact`` (capsule prefilter, Wang-Wang-Kim separation test,
then the chosen overlap measure), whose normal ``n`` points from i to j; i is pushed along -n.
The contact point is the midpoint of the two contact points; the law is
``warpmag.kernels.contact_law`` with R* = R_i R_j / (R_i + R_j) from the Gaussian curvature radii
at the two contact points and m* = m_i m_j / (m_i + m_j).
"""

import warp as wp

from .contact_law import ContactMaterial, contact_friction_force, contact_normal_force, contact_rolling_torque
from .ellipsoid import ellipsoid_contact
from .math import ellipsoid_gaussian_radius, safe_normalize

wp.set_module_options({"enable_backward": False})


@wp.func
def inv_inertia_along(q: wp.quat, inertia: wp.vec3, axis_world: wp.vec3):
    """a . I_w^-1 a for a world-frame vector ``a`` (I_w = R diag(I) R^T)."""
    ab = wp.quat_rotate_inv(q, axis_world)
    return ab[0] * ab[0] / inertia[0] + ab[1] * ab[1] / inertia[1] + ab[2] * ab[2] / inertia[2]


@wp.kernel
def eval_contact_ellipsoid(
    # Model:
    grid: wp.uint64,
    query_radius: float,
    particle_axes: wp.array[wp.vec3],
    particle_mass: wp.array[float],
    particle_inertia: wp.array[wp.vec3],
    material: ContactMaterial,
    method: int,
    pw_iter_max: int,
    newton_iter_max: int,
    descent_iter_max: int,
    # State in:
    particle_pos: wp.array[wp.vec3],
    particle_quat: wp.array[wp.quat],
    particle_vel: wp.array[wp.vec3],
    particle_omega: wp.array[wp.vec3],
    # State out:
    particle_f: wp.array[wp.vec3],
    particle_tau: wp.array[wp.vec3],
    contact_count: wp.array[wp.int32],
):
    i = wp.tid()
    xi = particle_pos[i]
    qi = particle_quat[i]
    hi = particle_axes[i]
    vi = particle_vel[i]
    wi = particle_omega[i]
    mi = particle_mass[i]
    ii = particle_inertia[i]
    f = wp.vec3(0.0)
    t = wp.vec3(0.0)
    count = int(0)
    query = wp.hash_grid_query(grid, xi, query_radius)
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        if j == i:
            continue
        xj = particle_pos[j]
        hj = particle_axes[j]
        r = xj - xi
        reach = hi[0] + hj[0]
        if wp.dot(r, r) >= reach * reach:
            continue
        qj = particle_quat[j]
        separated, depth, n, pa, pb, dist, lam, iters = ellipsoid_contact(
            xi, qi, hi, xj, qj, hj, method, -1.0, pw_iter_max, descent_iter_max, newton_iter_max, False
        )
        if separated or depth <= 0.0:
            continue
        count += 1
        p = 0.5 * (pa + pb)
        arm_i = p - xi
        arm_j = p - xj
        v_rel = (vi + wp.cross(wi, arm_i)) - (particle_vel[j] + wp.cross(particle_omega[j], arm_j))
        v_app = wp.dot(v_rel, n)  # > 0: i moves toward j
        mj = particle_mass[j]
        ij = particle_inertia[j]
        r_i = ellipsoid_gaussian_radius(hi, wp.quat_rotate_inv(qi, pa - xi))
        r_j = ellipsoid_gaussian_radius(hj, wp.quat_rotate_inv(qj, pb - xj))
        r_eff = r_i * r_j / (r_i + r_j)
        m_eff = mi * mj / (mi + mj)
        fn = contact_normal_force(material, depth, r_eff, m_eff, v_app)
        v_t = v_rel - v_app * n
        t_dir = safe_normalize(v_t, wp.vec3(1.0, 0.0, 0.0))
        inv_m_t = 1.0 / mi + 1.0 / mj + inv_inertia_along(qi, ii, wp.cross(arm_i, t_dir)) + inv_inertia_along(qj, ij, wp.cross(arm_j, t_dir))
        fc = -fn * n + contact_friction_force(material, fn, v_t, inv_m_t)
        w_rel = wi - particle_omega[j]
        w_dir = safe_normalize(w_rel - wp.dot(w_rel, n) * n, wp.vec3(1.0, 0.0, 0.0))
        inv_i_r = inv_inertia_along(qi, ii, w_dir) + inv_inertia_along(qj, ij, w_dir)
        f += fc
        t += wp.cross(arm_i, fc) + contact_rolling_torque(material, fn, r_eff, w_rel, n, inv_i_r)
    particle_f[i] = particle_f[i] + f
    particle_tau[i] = particle_tau[i] + t
    contact_count[i] = count
