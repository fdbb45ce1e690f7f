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

**Selective mass scaling** (``integrate_rigid_scaled``, a scene's ``[contact] mass_scaling``):
a particle whose contacts are stiffer than the explicit step resolves (the contact law caps them,
``kernels.contact_law``) moves with its mass and inertia scaled by s >= 1, the scale its stiffest
contact asked for at the last step (each contact stage raises ``scale_demand``). Only inertia is
scaled: gravity and drag stay the forces of the true mass (v += dt (F + m g) / (s m),
drag rate c / s), so equilibria and the drag-limited drift F / (m c) are unchanged, and the step
resolves the piles' contacts instead of capping them far below their Hertz stiffness. A free particle
keeps s = 1. The scale follows a rising demand at once and decays by SCALE_DECAY per step.
A contact is scaled only once S_n exceeds ``target_ratio`` k_max (``[contact] mass_scale_ratio``):
below that the cap leaves it as it is, or softens it a little, and its filings keep their
dynamics.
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


SCALE_DECAY = wp.constant(0.995)  # [-] per-step decay of the scale once the demand falls


@wp.kernel
def integrate_rigid_scaled(
    # Model:
    particle_mass: wp.array[float],
    particle_inertia: wp.array[wp.vec3],
    gravity: wp.vec3,
    linear_rate_dt: float,
    angular_rate_dt: float,
    dt: float,
    max_scale: float,
    target_ratio: float,
    # State in:
    particle_f: wp.array[wp.vec3],
    particle_tau: wp.array[wp.vec3],
    # State in/out (each thread touches only its own particle):
    particle_pos: wp.array[wp.vec3],
    particle_quat: wp.array[wp.quat],
    particle_vel: wp.array[wp.vec3],
    particle_omega: wp.array[wp.vec3],
    mass_scale: wp.array[float],
    scale_demand: wp.array[float],
    mass_eff: wp.array[float],
    inertia_eff: wp.array[wp.vec3],
):
    """``integrate_rigid`` with the inertia of particle i scaled by ``mass_scale[i]`` (the scale
    the contact stages used this step), then the next step's scale from ``scale_demand`` (reset
    to 0: the scale that brings the stiffest contact's S_n / k_max to ``target_ratio``) and the
    scaled mass and inertia the contact stages read (``mass_eff``, ``inertia_eff``).
    ``linear_rate_dt`` and ``angular_rate_dt`` are the drag rates times dt (0 without drag)."""
    i = wp.tid()
    s = mass_scale[i]
    m = particle_mass[i]
    v = particle_vel[i] + dt * (particle_f[i] / (m * s) + gravity / s)
    v = v * wp.exp(-linear_rate_dt / s)
    particle_pos[i] = particle_pos[i] + dt * v
    particle_vel[i] = v
    inertia = particle_inertia[i]
    q, w = integrate_rotation(particle_quat[i], particle_omega[i], particle_tau[i], inertia * s, wp.exp(-angular_rate_dt / s), dt)
    particle_quat[i] = q
    particle_omega[i] = w
    s_new = wp.clamp(wp.max(scale_demand[i] / target_ratio, SCALE_DECAY * s), 1.0, max_scale)
    mass_scale[i] = s_new
    scale_demand[i] = 0.0
    mass_eff[i] = m * s_new
    inertia_eff[i] = inertia * s_new


@wp.kernel
def apply_mass_scale(
    particle_mass: wp.array[float],
    particle_inertia: wp.array[wp.vec3],
    mass_scale: wp.array[float],
    mass_eff: wp.array[float],
    inertia_eff: wp.array[wp.vec3],
):
    """Scaled mass and inertia from ``mass_scale`` (a new or resumed run)."""
    i = wp.tid()
    mass_eff[i] = particle_mass[i] * mass_scale[i]
    inertia_eff[i] = particle_inertia[i] * mass_scale[i]


@wp.kernel
def advance_clock(clock: wp.array[wp.int32]):
    """The device's step counter (read by time-dependent kernels inside captured graphs)."""
    clock[0] = clock[0] + 1
