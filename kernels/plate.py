"""Particle-plate contact: exact ellipsoid-plane depth and the shared contact law.

The plate's top surface is the plane z = plate_z over |x| <= hx, |y| <= hy (its normal is +z,
pointing into the particle). The lowest point of an ellipsoid with M = R diag(a, b, c) is
c - M M^T e_z / |M^T e_z|, so its depth below the plane is plate_z - (c_z - |M^T e_z|): exact,
no iteration. A particle whose centre is beyond the plate's edge feels no plate (it falls off).
The plate is static: the law (``static_contact_wrench``) uses the particle's own effective mass at
the contact point, rotation included.
"""

import warp as wp

from .contact_law import ContactMaterial, raise_scale_demand, static_contact_wrench
from .math import ellipsoid_gaussian_radius, ellipsoid_support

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
    """Force [N] and torque about the centre [N m] of the plate on one ellipsoid, and the contact's
    stiffness ratio (``contact_stiffness_ratio``; 0 without contact)."""
    f = wp.vec3(0.0)
    t = wp.vec3(0.0)
    if wp.abs(pos[0]) > plate_half[0] or wp.abs(pos[1]) > plate_half[1]:
        return f, t, 0.0
    n = wp.vec3(0.0, 0.0, 1.0)
    low = ellipsoid_support(quat, axes, -n)  # centre -> lowest point
    depth = plate_z - (pos[2] + low[2])
    if depth <= 0.0:
        return f, t, 0.0
    # flat plate: R* is the ellipsoid's Gaussian curvature radius at its lowest point
    r_eff = ellipsoid_gaussian_radius(axes, wp.quat_rotate_inv(quat, low))
    # contact point half-way into the overlap; lever arm from the centre
    return static_contact_wrench(mat, depth, n, low + 0.5 * depth * n, r_eff, quat, vel, omega, mass, inertia)


@wp.func
def plate_motion(t: float, plate_z: float, amplitude: float, omega: float, start: float, stop: float):
    """Height [m] and vertical velocity [m/s] of the tapped plate at time ``t`` [s].

    z = plate_z + A (1 - cos(omega (t - start))) for start <= t < stop (stop <= start: no end):
    the plate starts and (after whole cycles) stops at rest, so switching the vibration on
    applies no velocity jump, only the acceleration A omega^2.
    """
    if amplitude <= 0.0 or t < start or (stop > start and t >= stop):
        return plate_z, 0.0
    ph = omega * (t - start)
    return plate_z + amplitude * (1.0 - wp.cos(ph)), amplitude * omega * wp.sin(ph)


@wp.kernel
def eval_plate_contact(
    # Model:
    particle_axes: wp.array[wp.vec3],
    particle_mass: wp.array[float],
    particle_inertia: wp.array[wp.vec3],
    plate_z: float,
    plate_half: wp.vec2,
    material: ContactMaterial,
    # Control (tapping):
    clock: wp.array[wp.int32],
    dt: float,
    amplitude: float,
    omega: float,
    start: float,
    stop: float,
    # State in:
    particle_pos: wp.array[wp.vec3],
    particle_quat: wp.array[wp.quat],
    particle_vel: wp.array[wp.vec3],
    particle_omega: wp.array[wp.vec3],
    # State out:
    particle_f: wp.array[wp.vec3],
    particle_tau: wp.array[wp.vec3],
    # Selective mass scaling (``track_scale``; the arrays are not read without it):
    track_scale: bool,
    mass_scale: wp.array[float],
    scale_demand: wp.array[float],
):
    """Plate contact; with ``amplitude > 0`` the plate vibrates (the law sees the relative velocity).

    With ``track_scale`` the inertia scale this contact needs (``mass_scale[i]`` times its
    stiffness ratio) raises ``scale_demand[i]``.
    """
    i = wp.tid()
    z, vz = plate_motion(float(clock[0]) * dt, plate_z, amplitude, omega, start, stop)
    f, t, ratio = plate_contact_wrench(
        particle_pos[i],
        particle_quat[i],
        particle_axes[i],
        particle_vel[i] - wp.vec3(0.0, 0.0, vz),
        particle_omega[i],
        particle_mass[i],
        particle_inertia[i],
        z,
        plate_half,
        material,
    )
    particle_f[i] = particle_f[i] + f
    particle_tau[i] = particle_tau[i] + t
    raise_scale_demand(track_scale, mass_scale, scale_demand, i, ratio)


