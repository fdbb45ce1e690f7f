"""Particle-plate contact: exact ellipsoid-plane depth and the shared contact law.

The plate's top surface is the plane z = plate_z over |x| <= hx, |y| <= hy (its normal is +z,
pointing into the particle). The lowest point of an ellipsoid with M = R diag(a, b, c) is
c - M M^T e_z / |M^T e_z|, so its depth below the plane is plate_z - (c_z - |M^T e_z|): exact,
no iteration. A particle whose centre is beyond the plate's edge feels no plate (it falls off).
"""

import warp as wp

from .contact_law import ContactMaterial, contact_friction_force, contact_normal_force, contact_rolling_torque
from .math import ellipsoid_gaussian_radius, ellipsoid_support, safe_normalize

wp.set_module_options({"enable_backward": False})


@wp.func
def plate_contact_wrench(
    pos: wp.vec3,
    quat: wp.quat,
    axes: wp.vec3,
    vel: wp.vec3,
    omega: wp.vec3,
    mass: float,
    inertia: wp.vec3,
    plate_z: float,
    plate_half: wp.vec2,
    mat: ContactMaterial,
):
    """Force [N] and torque about the centre [N m] of the plate on one ellipsoid."""
    f = wp.vec3(0.0)
    t = wp.vec3(0.0)
    if wp.abs(pos[0]) > plate_half[0] or wp.abs(pos[1]) > plate_half[1]:
        return f, t
    n = wp.vec3(0.0, 0.0, 1.0)
    arm = ellipsoid_support(quat, axes, -n)  # centre -> lowest point
    depth = plate_z - (pos[2] + arm[2])
    if depth <= 0.0:
        return f, t
    # contact point half-way into the overlap; lever arm from the centre
    arm = arm + 0.5 * depth * n
    v_c = vel + wp.cross(omega, arm)
    v_n = wp.dot(v_c, n)
    r_eff = ellipsoid_gaussian_radius(axes, wp.quat_rotate_inv(quat, arm - 0.5 * depth * n))
    fn = contact_normal_force(mat, depth, r_eff, mass, -v_n)
    v_t = v_c - v_n * n
    # effective inverse masses along the slip and about the rolling axis (body-frame inverse inertia)
    t_dir = safe_normalize(v_t, wp.vec3(1.0, 0.0, 0.0))
    rxt = wp.quat_rotate_inv(quat, wp.cross(arm, t_dir))
    inv_i = wp.cw_div(wp.vec3(1.0), inertia)
    inv_m_t = 1.0 / mass + wp.dot(rxt, wp.cw_mul(inv_i, rxt))
    w_roll = safe_normalize(omega - wp.dot(omega, n) * n, wp.vec3(1.0, 0.0, 0.0))
    wr_b = wp.quat_rotate_inv(quat, w_roll)
    inv_i_r = wp.dot(wr_b, wp.cw_mul(inv_i, wr_b))
    ft = contact_friction_force(mat, fn, v_t, inv_m_t)
    f = fn * n + ft
    t = wp.cross(arm, f) + contact_rolling_torque(mat, fn, r_eff, omega, n, inv_i_r)
    return f, t


@wp.kernel
def eval_plate_contact(
    # Model:
    particle_axes: wp.array[wp.vec3],
    particle_mass: wp.array[float],
    particle_inertia: wp.array[wp.vec3],
    plate_z: float,
    plate_half: wp.vec2,
    material: ContactMaterial,
    # State in:
    particle_pos: wp.array[wp.vec3],
    particle_quat: wp.array[wp.quat],
    particle_vel: wp.array[wp.vec3],
    particle_omega: wp.array[wp.vec3],
    # State out:
    particle_f: wp.array[wp.vec3],
    particle_tau: wp.array[wp.vec3],
):
    i = wp.tid()
    f, t = plate_contact_wrench(
        particle_pos[i],
        particle_quat[i],
        particle_axes[i],
        particle_vel[i],
        particle_omega[i],
        particle_mass[i],
        particle_inertia[i],
        plate_z,
        plate_half,
        material,
    )
    particle_f[i] = particle_f[i] + f
    particle_tau[i] = particle_tau[i] + t
