"""Contact law shared by every contact in warpmag (particle-plate, particle-particle, colliders).

Hertz normal spring with Hertz-Mindlin damping, regularised Coulomb friction with a static and
a dynamic coefficient, and optional rolling resistance.

Conventions: ``n`` is the unit contact normal pointing from the other body *into this body*
(the direction this body is pushed); ``depth`` > 0 is the overlap [m]; ``v_rel`` is this body's
contact-point velocity minus the other body's [m/s]. Forces returned act on this body [N].

.. math::

    F_n = \\tfrac43 E^* \\sqrt{R^*}\\,\\delta^{3/2} - 2\\sqrt{5/6}\\,\\beta\\sqrt{S_n m^*}\\,v_n,
    \\qquad S_n = 2E^*\\sqrt{R^*\\delta},\\quad \\beta = \\frac{\\ln e}{\\sqrt{\\ln^2 e + \\pi^2}}

(v_n > 0 when approaching), clamped at F_n >= 0 (no adhesion). Friction opposes the tangential
slip velocity v_t with magnitude mu(|v_t|) F_n tanh(|v_t| / v_eps), where
mu(s) = mu_d + (mu_s - mu_d) exp(-s / (10 v_eps)) (a Stribeck-like static peak).
"""

import math

import warp as wp

wp.set_module_options({"enable_backward": False})

HERTZ_DAMPING = wp.constant(2.0 * math.sqrt(5.0 / 6.0))  # [-] Hertz-Mindlin damping prefactor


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
    slip within one explicit step (a regularised Coulomb law is a stiff damper at low slip)."""


@wp.func
def contact_normal_force(mat: ContactMaterial, depth: float, r_eff: float, m_eff: float, v_approach: float):
    """Hertz normal force magnitude [N] (>= 0) for overlap ``depth`` and approach speed ``v_approach``."""
    sq = wp.sqrt(r_eff * depth)
    spring = 4.0 / 3.0 * mat.e_star * sq * depth
    s_n = 2.0 * mat.e_star * sq
    damp = -HERTZ_DAMPING * mat.beta * wp.sqrt(s_n * m_eff) * v_approach
    return wp.max(spring + damp, 0.0)


@wp.func
def contact_friction_force(mat: ContactMaterial, f_normal: float, v_tangent: wp.vec3, inv_mass_t: float):
    """Regularised Coulomb friction [N] opposing the tangential slip velocity ``v_tangent``.

    ``inv_mass_t`` is the inverse effective mass of the contact point along the slip,
    1/m + (r x t) . I_w^-1 (r x t) summed over both bodies [1/kg]. The force is capped at half
    the impulse that would stop the slip in one step, m_t |v_t| / (2 dt): without the cap the
    low-slip branch (a damper of rate mu F_n / (v_eps m_t)) is far stiffer than 1/dt and the
    explicit step amplifies instead of damping.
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
    if mat.mu_rolling <= 0.0 or s < 1.0e-12:
        return wp.vec3(0.0)
    mag = wp.min(mat.mu_rolling * r_eff * f_normal, 0.5 * s / (inv_inertia_r * mat.dt))
    return -(mag / s) * w_roll
