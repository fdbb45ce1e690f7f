"""Contact law shared by every contact in warpmag (particle-plate, particle-particle, colliders).

Hertz normal spring with Hertz-Mindlin damping, regularised Coulomb friction with a static and
a dynamic coefficient, and optional rolling resistance.

Conventions: ``n`` is the unit contact normal pointing from the other body *into this body*
(the direction this body is pushed); ``depth`` > 0 is the overlap [m]; ``v_rel`` is this body's
contact-point velocity minus the other body's [m/s]. Forces returned act on this body [N].

.. math::

    F_n = \\tfrac43 E^* \\sqrt{R^*}\\,\\delta^{3/2} - 2\\sqrt{5/6}\\,\\beta\\sqrt{S_n m_n}\\,v_n,
    \\qquad S_n = 2E^*\\sqrt{R^*\\delta},\\quad \\beta = \\frac{\\ln e}{\\sqrt{\\ln^2 e + \\pi^2}}

(v_n > 0 when approaching). ``m_n`` is the effective mass of the contact point along the normal,
``1 / m_n = 1/m_i + 1/m_j + (r_i x n) . I_i^-1 (r_i x n) + (r_j x n) . I_j^-1 (r_j x n)``: for a
needle touching at its tip the rotation makes it about m/6, and that (not m) sets both the
restitution and the explicit step's stability limit.

The damping force is not clamped: with this beta the damped Hertz oscillator rebounds with
exactly the restitution e (a float64 ODE integration gives e to 1e-9 for e = 0.1 .. 0.99),
whereas clamping F_n >= 0 ("no adhesion") raises the rebound to 0.40 for e = 0.3 and 0.25 for
e = 0.1. The transient tension only acts while the bodies separate and vanishes with the overlap
(S_n ~ delta^1/2). Friction and rolling resistance use max(F_n, 0).

**Stiffness limit.** The symplectic Euler step is stable only for omega dt < 2, with
omega^2 = S_n / m_n. Deep or fast contacts of needle tips exceed that at the scenes' dt (a tip
on the plate rocking at 0.07 c overlap had omega dt = 1.8), and the energy pumped in by the
unstable step deepens the next contact: that runaway is what made settling piles explode (with
every overlap measure). Where the Hertz tangent stiffness S_n exceeds
k_max = STIFFNESS_LIMIT m_n / dt^2, the spring continues linearly with slope k_max (continuous,
monotone, still a potential), and the damping uses S_n = k_max; the damping rate is capped at
DAMPING_LIMIT / dt. A contact resolved by the step (omega dt < 1/2, i.e. more than ~12 steps per
oscillation period) is unchanged.

Friction opposes the tangential slip velocity v_t with magnitude mu(|v_t|) F_n tanh(|v_t| / v_eps),
where mu(s) = mu_d + (mu_s - mu_d) exp(-s / (10 v_eps)) (a Stribeck-like static peak).
"""

import math

import warp as wp

wp.set_module_options({"enable_backward": False})

HERTZ_DAMPING = wp.constant(2.0 * math.sqrt(5.0 / 6.0))  # [-] Hertz-Mindlin damping prefactor
STIFFNESS_LIMIT = wp.constant(0.25)  # [-] max (omega dt)^2 of one contact: omega dt <= 0.5
DAMPING_LIMIT = wp.constant(0.5)  # [-] max damping rate times dt (explicit damper stable below 2)


@wp.struct
class ContactMaterial:
    """Contact law parameters (from the scene's [contact] table)."""

    e_star: float
    """Effective Young's modulus E* = E / (2 (1 - nu^2)) for two bodies of the same material [Pa]."""
    beta: float
    """ln(e) / sqrt(ln(e)^2 + pi^2) from the restitution coefficient e [-] (<= 0)."""
    mu_static: float
    mu_dynamic: float
    v_eps: float
    """Friction regularisation speed [m/s]."""
    mu_rolling: float
    dt: float
    """Time step [s]: friction and rolling resistance are capped so that neither can reverse the
    slip within one explicit step (a regularised Coulomb law is a stiff damper at low slip), and
    the normal stiffness is limited to what the step resolves (see the module docstring)."""


@wp.func
def contact_normal_force(mat: ContactMaterial, depth: float, r_eff: float, inv_mass_n: float, v_approach: float):
    """Normal force magnitude [N] for overlap ``depth`` [m] and approach speed ``v_approach`` [m/s].

    Args:
        r_eff: effective radius R* [m].
        inv_mass_n: inverse effective mass of the contact point along the normal [1/kg]
            (translation and rotation of both bodies; a static body contributes 0).

    Returns:
        The signed normal force (positive pushes apart; negative only through damping while
        separating).
    """
    if depth <= 0.0:
        return 0.0
    dt = mat.dt
    k_max = STIFFNESS_LIMIT / (inv_mass_n * dt * dt)
    root_r = wp.sqrt(r_eff)
    # depth at which the Hertz tangent stiffness 2 E* sqrt(R delta) reaches k_max
    d_lim = k_max / (2.0 * mat.e_star * root_r)
    d_lim = d_lim * d_lim
    spring = float(0.0)
    s_n = float(0.0)
    if depth <= d_lim:
        sq = root_r * wp.sqrt(depth)
        spring = 4.0 / 3.0 * mat.e_star * sq * depth
        s_n = 2.0 * mat.e_star * sq
    else:
        spring = 4.0 / 3.0 * mat.e_star * root_r * wp.sqrt(d_lim) * d_lim + k_max * (depth - d_lim)
        s_n = k_max
    c = -HERTZ_DAMPING * mat.beta * wp.sqrt(s_n / inv_mass_n)
    c = wp.min(c, DAMPING_LIMIT / (inv_mass_n * dt))
    return spring + c * v_approach


@wp.func
def contact_stiffness_ratio(mat: ContactMaterial, depth: float, r_eff: float, inv_mass_n: float):
    """S_n / k_max: the Hertz tangent stiffness at overlap ``depth`` over the explicit step's limit.

    Above 1 the spring is capped (see the module docstring); scaling the inertia of both bodies
    by this ratio lifts the cap (the selective mass scaling of ``[contact] mass_scaling``).
    0 for a contact that does not touch.
    """
    if depth <= 0.0:
        return 0.0
    return 2.0 * mat.e_star * wp.sqrt(r_eff * depth) * inv_mass_n * mat.dt * mat.dt / STIFFNESS_LIMIT


@wp.func
def raise_scale_demand(track: bool, mass_scale: wp.array[float], scale_demand: wp.array[float], i: int, ratio: float):
    """Raise particle i's ``scale_demand`` to the inertia scale its contact of stiffness ratio
    ``ratio`` needs (``mass_scale[i]`` times the ratio); nothing without ``track`` (the arrays are
    then not touched). Thread i alone writes entry i."""
    if track:
        scale_demand[i] = wp.max(scale_demand[i], ratio * mass_scale[i])


@wp.func
def contact_friction_force(mat: ContactMaterial, f_normal: float, v_tangent: wp.vec3, inv_mass_t: float):
    """Regularised Coulomb friction [N] opposing the tangential slip velocity ``v_tangent``.

    ``inv_mass_t`` is the inverse effective mass of the contact point along the slip,
    1/m + (r x t) . I_w^-1 (r x t) summed over both bodies [1/kg]. The force is capped at half
    the impulse that would stop the slip in one step, m_t |v_t| / (2 dt): without the cap the
    low-slip branch (a damper of rate mu F_n / (v_eps m_t)) is far stiffer than 1/dt and the
    explicit step amplifies instead of damping. ``f_normal`` <= 0 gives no friction.
    """
    s = wp.length(v_tangent)
    if s < 1.0e-12 or f_normal <= 0.0:
        return wp.vec3(0.0)
    mu = mat.mu_dynamic + (mat.mu_static - mat.mu_dynamic) * wp.exp(-s / (10.0 * mat.v_eps))
    mag = wp.min(mu * f_normal * wp.tanh(s / mat.v_eps), 0.5 * s / (inv_mass_t * mat.dt))
    return -(mag / s) * v_tangent


@wp.func
def contact_rolling_torque(mat: ContactMaterial, f_normal: float, r_eff: float, omega_rel: wp.vec3, n: wp.vec3, inv_inertia_r: float):
    """Rolling resistance torque [N m]: mu_r R* F_n against the relative rolling angular velocity.

    ``inv_inertia_r`` is the inverse moment of inertia about the rolling axis [1/(kg m^2)]; the
    torque is capped at half of what stops the rolling in one step, as for friction.
    """
    w_roll = omega_rel - wp.dot(omega_rel, n) * n
    s = wp.length(w_roll)
    if mat.mu_rolling <= 0.0 or s < 1.0e-12 or f_normal <= 0.0:
        return wp.vec3(0.0)
    mag = wp.min(mat.mu_rolling * r_eff * f_normal, 0.5 * s / (inv_inertia_r * mat.dt))
    return -(mag / s) * w_roll


@wp.func
def inv_inertia_along(q: wp.quat, inertia: wp.vec3, axis_world: wp.vec3):
    """a . I_w^-1 a [1/(kg m^2)] for a world vector ``a`` (I_w = R diag(I) R^T, body principal I)."""
    ab = wp.quat_rotate_inv(q, axis_world)
    return ab[0] * ab[0] / inertia[0] + ab[1] * ab[1] / inertia[1] + ab[2] * ab[2] / inertia[2]


@wp.func
def static_contact_wrench(
    mat: ContactMaterial,
    depth: float,
    n: wp.vec3,
    arm: wp.vec3,
    r_eff: float,
    quat: wp.quat,
    vel: wp.vec3,
    omega: wp.vec3,
    mass: float,
    inertia: wp.vec3,
):
    """Force [N], torque about the centre [N m] and stiffness ratio (``contact_stiffness_ratio``)
    on a body touching a static obstacle.

    Args:
        depth: overlap [m] (> 0).
        n: unit normal pointing from the obstacle into the body (the push direction).
        arm: contact point minus the body's centre [m].
        r_eff: effective radius R* [m].
    """
    v_c = vel + wp.cross(omega, arm)
    v_n = wp.dot(v_c, n)
    inv_i = wp.cw_div(wp.vec3(1.0), inertia)
    inv_m_n = 1.0 / mass + inv_inertia_along(quat, inertia, wp.cross(arm, n))
    fn = contact_normal_force(mat, depth, r_eff, inv_m_n, -v_n)
    v_t = v_c - v_n * n
    # effective inverse masses along the slip and about the rolling axis
    t_dir = v_t
    tl = wp.length(v_t)
    if tl > 1.0e-30:
        t_dir = v_t / tl
    else:
        t_dir = wp.vec3(1.0, 0.0, 0.0)
    inv_m_t = 1.0 / mass + inv_inertia_along(quat, inertia, wp.cross(arm, t_dir))
    w_roll = omega - wp.dot(omega, n) * n
    wl = wp.length(w_roll)
    if wl > 1.0e-30:
        w_roll = w_roll / wl
    else:
        w_roll = wp.vec3(1.0, 0.0, 0.0)
    inv_i_r = inv_inertia_along(quat, inertia, w_roll)
    ft = contact_friction_force(mat, fn, v_t, inv_m_t)
    f = fn * n + ft
    t = wp.cross(arm, f) + contact_rolling_torque(mat, fn, r_eff, omega, n, inv_i_r)
    return f, t, contact_stiffness_ratio(mat, depth, r_eff, inv_m_n)
