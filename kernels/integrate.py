"""Rigid-body time integration of ellipsoids.

Translation: symplectic Euler, v += dt (F/m + g); v *= exp(-c_lin dt); x += dt v.

Rotation: the world angular momentum L = R I R^T omega receives the torque impulse and the drag
factor, then the free rotation over dt is integrated by the symmetric splitting of Dullweber,
Reich and Leimkuhler (1997): the kinetic energy sum_k L_k^2 / (2 I_k) is split by body axis, and
each part is an exact rotation about that axis (x: dt/2, y: dt/2, z: dt, y: dt/2, x: dt/2). Each
sub-flow rotates the body-frame momentum by -theta and the orientation by +theta about the same
axis, so |L| and the world-frame L are conserved exactly (to rounding), and the energy error stays
bounded at O(dt^2) with no drift. The quaternion is renormalised every step.

The angular velocity in the state is in the world frame [rad/s]; inertia is the body-frame
principal diagonal (I_x, I_y, I_z) of the ellipsoid [kg m^2].
"""

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func
def free_rotation_substep(q: wp.quatd, l_body: wp.vec3d, inertia: wp.vec3d, axis: int, h: wp.float64):
    """Exact flow of H_k = L_k^2 / (2 I_k) over time ``h`` about body axis ``axis`` (float64)."""
    theta = h * l_body[axis] / inertia[axis]
    c = wp.cos(theta)
    s = wp.sin(theta)
    hs = wp.sin(wp.float64(0.5) * theta)
    hc = wp.cos(wp.float64(0.5) * theta)
    zero = wp.float64(0.0)
    lb = l_body
    if axis == 0:
        # rotate (L_y, L_z) by -theta about x
        lb = wp.vec3d(l_body[0], c * l_body[1] + s * l_body[2], -s * l_body[1] + c * l_body[2])
        q = q * wp.quatd(hs, zero, zero, hc)
    elif axis == 1:
        lb = wp.vec3d(c * l_body[0] - s * l_body[2], l_body[1], s * l_body[0] + c * l_body[2])
        q = q * wp.quatd(zero, hs, zero, hc)
    else:
        lb = wp.vec3d(c * l_body[0] + s * l_body[1], -s * l_body[0] + c * l_body[1], l_body[2])
        q = q * wp.quatd(zero, zero, hs, hc)
    return q, lb


@wp.func
def integrate_rotation(q32: wp.quat, omega32: wp.vec3, tau32: wp.vec3, inertia32: wp.vec3, drag: float, dt32: float):
    """Advance orientation and world angular velocity by ``dt`` under torque ``tau``.

    Evaluated in float64: float32 cos/sin of the small per-step angles are biased (cos(theta)
    rounds toward 1 for theta < 3e-4), which made |L| drift by ~1e-3 over 1e4 steps; float64
    brings the drift down to the unbiased rounding of the stored float32 state.
    """
    q = wp.normalize(wp.quatd(q32))
    inertia = wp.vec3d(inertia32)
    dt = wp.float64(dt32)
    w_b = wp.quat_rotate_inv(q, wp.vec3d(omega32))
    l_world = wp.quat_rotate(q, wp.cw_mul(inertia, w_b)) + dt * wp.vec3d(tau32)
    l_world = l_world * wp.float64(drag)
    lb = wp.quat_rotate_inv(q, l_world)
    h = wp.float64(0.5) * dt
    q, lb = free_rotation_substep(q, lb, inertia, 0, h)
    q, lb = free_rotation_substep(q, lb, inertia, 1, h)
    q, lb = free_rotation_substep(q, lb, inertia, 2, dt)
    q, lb = free_rotation_substep(q, lb, inertia, 1, h)
    q, lb = free_rotation_substep(q, lb, inertia, 0, h)
    q = wp.normalize(q)
    omega_new = wp.quat_rotate(q, wp.cw_div(lb, inertia))
    return wp.quat(q), wp.vec3(omega_new)


@wp.kernel
def integrate_rigid(
    # Model:
    particle_inv_mass: wp.array[float],
    particle_inertia: wp.array[wp.vec3],
    gravity: wp.vec3,
    linear_damping: float,
    angular_damping: float,
    dt: float,
    # State in:
    particle_f: wp.array[wp.vec3],
    particle_tau: wp.array[wp.vec3],
    # State in/out (each thread touches only its own particle):
    particle_pos: wp.array[wp.vec3],
    particle_quat: wp.array[wp.quat],
    particle_vel: wp.array[wp.vec3],
    particle_omega: wp.array[wp.vec3],
):
    i = wp.tid()
    v = particle_vel[i] + dt * (particle_f[i] * particle_inv_mass[i] + gravity)
    v = v * linear_damping
    particle_pos[i] = particle_pos[i] + dt * v
    particle_vel[i] = v
    q, w = integrate_rotation(particle_quat[i], particle_omega[i], particle_tau[i], particle_inertia[i], angular_damping, dt)
    particle_quat[i] = q
    particle_omega[i] = w


@wp.kernel
def clear_wrench(particle_f: wp.array[wp.vec3], particle_tau: wp.array[wp.vec3]):
    i = wp.tid()
    particle_f[i] = wp.vec3(0.0)
    particle_tau[i] = wp.vec3(0.0)
