"""Static magnetic field sources: magnets, coils, wires, dipoles (host side, float64 references).

Every source gives the flux density **B [T]** and its gradient ``G[i, j] = dB_i/dx_j [T/m]`` at
points in metres, two ways:

* ``source.field(points)`` -> (N, 3) and ``source.gradient(points)`` -> (N, 3, 3): vectorised
  NumPy float64 on the CPU, the reference the device code is tested against;
* ``Superposition(sources).to_device(device)`` -> :class:`DeviceField`, flat float32 device
  arrays that any kernel can pass to ``warpmag.kernels.fields.eval_field`` /
  ``eval_field_gradient`` / ``eval_field_and_gradient``.

The formulas (one set, written twice: NumPy here and Warp in ``kernels/fields.py``) are chosen
to avoid catastrophic cancellation near axes, edges and wires; ``docs/design/magnetics.md``
derives them. In short:

* cuboid: magnetic surface charges, corner sums of ``ln(v + R)`` and ``atan`` terms with
  ``v + R`` evaluated as ``(u^2 + w^2) / (R - v)`` when ``v < 0``, after reflecting the point
  into the positive octant (so points on the extension of an edge stay finite); analytic
  gradient from the same corner terms;
* cylinder (axial) and solenoid: the exact finite current sheet of Derby & Olbert (2010) with
  Bulirsch's ``cel``; gradient from ``dB/dz = n [B_loop(z + L/2) - B_loop(z - L/2)]`` (the end
  loops of the sheet), curl B = 0 and div B = 0;
* current loop: complete elliptic integrals written as ``K``, ``B = (E - kc^2 K)/m`` and
  ``S = (2B - K)/m``, each from one Bulirsch/AGM run with the first step unrolled, so no
  ``(K - E)/m``-type cancellation near the axis or far away; analytic gradient from
  ``dK/dm = B/(2 kc^2)``, ``dB/dm = -S/2``, ``m dS/dm = -(2S + B/(2 kc^2))``;
* finite straight wire: Hanson & Hirshman (2002), with ``R_i + R_f - L`` summed from two
  positive, cancellation-free parts; analytic gradient. An open segment is not a closed
  circuit, so its gradient alone is not symmetric; a closed chain of wires is;
* point dipole, uniform field, magnetised sphere (a dipole outside, 2/3 J inside): closed forms.

Each source type is one class (kind, scene table, device record, host maths, drawing): see
:class:`Source`.

Units: SI. Magnets take the polarization ``J = mu0 M`` [T]; coils and wires the current [A];
dipoles the moment [A·m²]. Inside a magnet ``B = mu0 (H + M)``; outside, ``H = B / mu0``.
Quaternions are Warp's ``(x, y, z, w)``, body to world.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import Annotated, ClassVar, Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from warpmag.kernels import fields as _kf

from .constants import MU_0
from .primitives import Primitive
from .rotation import quat_rotate, quat_to_matrix, quat_z_to
from .schema import FiniteFloat, NonNegFloat, PositiveFloat, Quat, Strict, Vec3, nonzero

SOURCE_STRIDE = _kf.SOURCE_STRIDE
"""Number of float32 slots per source record in :attr:`DeviceField.source_data`."""

SOURCE_CLASSES: dict[str, type[Source]] = {}
"""Every source type by its scene-file name (``type = "..."``), in the order the classes are
defined; each class registers itself (``Source.__init_subclass__``). The scene schema, the
scene-format reference and ``source_from_config`` are built from it."""

_CEL_TOL = 1.0e-8  # Bulirsch stopping rule; quadratic convergence gives ~1e-16 at exit


# ----------------------------------------------------------------------------------------------
# small helpers
# ----------------------------------------------------------------------------------------------


def _as_points(points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim == 1:
        p = p.reshape(1, 3)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {p.shape}")
    return p


def _vec3(v, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be a finite 3-vector, got {v!r}")
    return a


def _unit(v, name: str) -> np.ndarray:
    a = _vec3(v, name)
    n = np.linalg.norm(a)
    if n == 0.0:
        raise ValueError(f"{name} must be non-zero")
    return a / n


def _positive(x, name: str) -> float:
    x = float(x)
    if not (x > 0.0 and math.isfinite(x)):
        raise ValueError(f"{name} must be positive and finite, got {x!r}")
    return x


def _cel(kc, p, c, s):
    """Bulirsch's general complete elliptic integral, vectorised float64.

    cel(kc, p, c, s) = int_0^{pi/2} (c cos^2 t + s sin^2 t) / ((cos^2 t + p sin^2 t)
    sqrt(cos^2 t + kc^2 sin^2 t)) dt, for kc != 0 (Bulirsch 1969, Numer. Math. 13, 305).
    """
    kc, p, c, s = np.broadcast_arrays(*(np.asarray(x, dtype=np.float64) for x in (kc, p, c, s)))
    kc, p, c, s = kc.copy(), p.copy(), c.copy(), s.copy()
    pos = p > 0.0
    pp = np.where(pos, np.sqrt(np.where(pos, p, 1.0)), 0.0)
    s = np.where(pos, s / np.where(pos, pp, 1.0), s)
    neg = ~pos
    if np.any(neg):
        f = kc[neg] ** 2
        q = 1.0 - f
        g = 1.0 - p[neg]
        f = f - p[neg]
        q = q * (s[neg] - c[neg] * p[neg])
        ppn = np.sqrt(f / g)
        cn = (c[neg] - s[neg]) / g
        s[neg] = -q / (g * g * ppn) + cn * ppn
        c[neg] = cn
        pp[neg] = ppn
    return _cel_iterate(np.abs(kc), pp, c, s)


def _cel_iterate(qc, p, c, s):
    em = np.ones_like(qc)
    kk = qc.copy()
    while True:
        g = kk / p
        c, s = c + s / p, 2.0 * (s + c * g)
        p = p + g
        g = em
        em = em + qc
        if np.all(np.abs(g - qc) <= g * _CEL_TOL):
            break
        qc = 2.0 * np.sqrt(kk)
        kk = em * qc
    return 0.5 * np.pi * (s + c * em) / (em * (em + p))


def _elliptic_kbs(kc):
    """K(m), B(m) = (E - kc^2 K)/m and S(m) = (2B - K)/m for kc = sqrt(1 - m), without cancellation.

    All three are cel(kc, 1, c, s): K = (1, 1), B = (1, 0) and m S = cel(kc, 1, 1, -1). The
    first AGM step is done by hand so that S starts as (c, s) = (0, -2/(1 + kc)) with the factor
    m divided out exactly; every later step adds same-signed terms. S(0) = -pi/16.
    """
    kc = np.asarray(kc, dtype=np.float64)
    one = np.ones_like(kc)
    # state after the first iteration (p = 1, em = 1, qc = kk = kc)
    p = 1.0 + kc
    em = 1.0 + kc
    cs = [(2.0 * one, 2.0 * (1.0 + kc)), (one, 2.0 * kc), (0.0 * one, -2.0 / (1.0 + kc))]
    g = one
    qc = kc.copy()
    kk = kc.copy()
    out_c = [c for c, _ in cs]
    out_s = [s for _, s in cs]
    while not np.all(np.abs(g - qc) <= g * _CEL_TOL):
        qc = 2.0 * np.sqrt(kk)
        kk = em * qc
        g = kk / p
        for i in range(3):
            out_c[i], out_s[i] = out_c[i] + out_s[i] / p, 2.0 * (out_s[i] + out_c[i] * g)
        p = p + g
        g = em
        em = em + qc
    den = em * (em + p)
    return tuple(0.5 * np.pi * (out_s[i] + out_c[i] * em) / den for i in range(3))


def _axisymmetric_to_world(rel, axis, b_rho, b_z, d_zz, d_zrho, hoop, want_grad):
    """Assemble world B and G from cylindrical components about ``axis`` through the origin of ``rel``.

    ``hoop`` = B_rho / rho; d_rhorho follows from div B = 0: d_rhorho = -d_zz - hoop.
    """
    z = rel @ axis
    rvec = rel - z[:, None] * axis[None, :]
    rho = np.linalg.norm(rvec, axis=1)
    safe = rho > 0.0
    e = np.zeros_like(rel)
    e[safe] = rvec[safe] / rho[safe, None]
    bfield = b_rho[:, None] * e + b_z[:, None] * axis[None, :]
    if not want_grad:
        return bfield, None
    d_rr = -d_zz - hoop
    n = axis[None, :, None] * axis[None, None, :]
    ee = e[:, :, None] * e[:, None, :]
    en = e[:, :, None] * axis[None, None, :]
    eye = np.eye(3)[None]
    grad = (
        d_rr[:, None, None] * ee
        + hoop[:, None, None] * (eye - n - ee)
        + d_zrho[:, None, None] * (en + np.transpose(en, (0, 2, 1)))
        + d_zz[:, None, None] * n
    )
    return bfield, grad


def _loop_cyl(radius, pref, rho, z):
    """Loop of radius a in the plane z = 0: (B_rho, B_z, d_zz, d_zrho, hoop) with prefactor mu0 I/(pi a).

    In units r = rho/a, t = z/a, x0 = t^2 + (1 + r)^2, m = 4r/x0, kc^2 = (t^2 + (1 - r)^2)/x0:
    B_z = P [K - r m S + (1 - r) m B / kc^2] / x0^1.5 and B_rho = P t m (S + B/kc^2) / x0^1.5.
    Points on the wire (kc = 0) return zeros.
    """
    a = radius
    r = rho / a
    t = z / a
    x0 = t * t + (1.0 + r) ** 2
    kc2 = (t * t + (1.0 - r) ** 2) / x0
    on_wire = kc2 <= 0.0
    kc2 = np.where(on_wire, 1.0, kc2)
    m = 4.0 * r / x0
    kk, bb, ss = _elliptic_kbs(np.sqrt(kc2))
    x15 = x0 * np.sqrt(x0)
    nn = kk - r * m * ss + (1.0 - r) * m * bb / kc2
    w = ss + bb / kc2
    q = m * w
    b_z = pref * nn / x15
    b_rho = pref * t * q / x15
    hoop = pref * t * w * 4.0 / (a * x0 * x15)
    # derivatives with respect to m (see module docstring)
    dmS = -ss - bb / (2.0 * kc2)  # d(m S)/dm
    dmB = bb / kc2 - m * ss / (2.0 * kc2) + m * bb / (kc2 * kc2)  # d(m B / kc^2)/dm
    dn = bb / (2.0 * kc2) - r * dmS + (1.0 - r) * dmB
    dq = dmS + dmB
    d_zz = -pref * (2.0 * t / (x0 * x15)) * (m * dn + 1.5 * nn) / a
    d_zrho = pref / x15 * (q - (2.0 * t * t / x0) * (m * dq + 1.5 * q)) / a
    out = [np.where(on_wire, 0.0, v) for v in (b_rho, b_z, d_zz, d_zrho, hoop)]
    return tuple(out)


def _sheet_cyl(radius, half_length, b0, rho, z, want_grad):
    """Finite cylindrical current sheet (Derby & Olbert 2010): B0 = mu0 n I [T], radius a, half length b.

    B_rho = (B0/pi) [alpha+ m+ S+ - alpha- m- S-],
    B_z = (B0/pi) a/(a + rho) [beta+ cel(k+, g^2, 1, g) - beta- cel(k-, g^2, 1, g)], g = (a-rho)/(a+rho),
    with z+- = z +- b, den = sqrt(z+-^2 + (a + rho)^2), alpha = a/den, beta = z+-/den,
    m = 4 a rho / den^2, kc^2 = (z+-^2 + (a - rho)^2) / den^2.
    """
    a = radius
    gam = (a - rho) / (a + rho)
    b_rho = np.zeros_like(rho)
    b_z = np.zeros_like(rho)
    hoop = np.zeros_like(rho)
    sing = np.zeros(rho.shape, dtype=bool)
    for sign, zz in ((1.0, z + half_length), (-1.0, z - half_length)):
        den2 = zz * zz + (a + rho) ** 2
        den = np.sqrt(den2)
        kc2 = (zz * zz + (a - rho) ** 2) / den2
        sing |= kc2 <= 0.0
        kc = np.sqrt(np.where(kc2 > 0.0, kc2, 1.0))
        _, _, ss = _elliptic_kbs(kc)
        alpha = a / den
        beta = zz / den
        m = 4.0 * a * rho / den2
        c2 = _cel(kc, gam * gam, 1.0, gam)
        b_rho += sign * alpha * m * ss
        hoop += sign * alpha * (4.0 * a / den2) * ss
        b_z += sign * beta * c2
    b_rho *= b0 / np.pi
    hoop *= b0 / np.pi
    b_z *= b0 / np.pi * a / (a + rho)
    if not want_grad:
        d_zz = d_zrho = np.zeros_like(rho)
    else:
        pref = b0 / (np.pi * a)  # mu0 (n I) / (pi a): the end loops carry n I per unit length
        br_p, bz_p, _, _, _ = _loop_cyl(a, pref, rho, z + half_length)
        br_m, bz_m, _, _, _ = _loop_cyl(a, pref, rho, z - half_length)
        d_zz = bz_p - bz_m
        d_zrho = br_p - br_m
    out = [np.where(sing, 0.0, v) for v in (b_rho, b_z, d_zz, d_zrho, hoop)]
    return tuple(out)


def _stable_v_plus_r(v, r, uw2):
    """v + R with R = sqrt(uw2 + v^2), as uw2 / (R - v) when v < 0 (no cancellation)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(v >= 0.0, v + r, uw2 / (r - v))


def _cuboid_core_z(p, half):
    """H-like field and gradient of a box with unit z-polarization (B = J * result), local frame.

    p (N, 3) local coordinates, half (3,) half edge lengths. Reflects into the positive octant
    first: the surface charges are even in x and y and odd in z, so H(r) = s_z S H(S r) and
    G(r) = s_z S G(S r) S with S = diag(sign).
    """
    sgn = np.where(p >= 0.0, 1.0, -1.0)
    x, y, z = (np.abs(p[:, i]) for i in range(3))
    a, b, c = half
    h = np.zeros((p.shape[0], 3))
    g = np.zeros((p.shape[0], 3, 3))
    for sigma, z0 in ((1.0, c), (-1.0, -c)):
        w = z - z0
        ww = w * w
        wsgn = np.where(w >= 0.0, 1.0, -1.0)
        for su, u in ((-1.0, x - a), (1.0, x + a)):
            for sv, v in ((-1.0, y - b), (1.0, y + b)):
                s = sigma * su * sv
                r = np.sqrt(u * u + v * v + ww)
                qv = _stable_v_plus_r(v, r, u * u + ww)
                qu = _stable_v_plus_r(u, r, v * v + ww)
                ok = (qv > 0.0) & (qu > 0.0) & (r > 0.0)
                with np.errstate(divide="ignore", invalid="ignore"):
                    lqv = np.where(ok, np.log(np.where(ok, qv, 1.0)), 0.0)
                    lqu = np.where(ok, np.log(np.where(ok, qu, 1.0)), 0.0)
                    at = np.arctan2(u * v * wsgn, np.abs(w) * r)
                    inv_r = np.where(ok, 1.0 / np.where(ok, r, 1.0), 0.0)
                    rqv = np.where(ok, inv_r / np.where(ok, qv, 1.0), 0.0)
                    rqu = np.where(ok, inv_r / np.where(ok, qu, 1.0), 0.0)
                h[:, 0] += s * (-lqv)
                h[:, 1] += s * (-lqu)
                h[:, 2] += s * at
                gxx = -u * rqv
                gyy = -v * rqu
                gxy = -inv_r
                gxz = -w * rqv
                gyz = -w * rqu
                g[:, 0, 0] += s * gxx
                g[:, 1, 1] += s * gyy
                g[:, 2, 2] -= s * (gxx + gyy)
                g[:, 0, 1] += s * gxy
                g[:, 0, 2] += s * gxz
                g[:, 1, 2] += s * gyz
    g[:, 1, 0] = g[:, 0, 1]
    g[:, 2, 0] = g[:, 0, 2]
    g[:, 2, 1] = g[:, 1, 2]
    h /= 4.0 * np.pi
    g /= 4.0 * np.pi
    inside = (x < a) & (y < b) & (z < c)
    h[inside, 2] += 1.0
    sz = sgn[:, 2]
    h = sz[:, None] * sgn * h
    g = sz[:, None, None] * sgn[:, :, None] * g * sgn[:, None, :]
    return h, g


# ----------------------------------------------------------------------------------------------
# sources
# ----------------------------------------------------------------------------------------------


def _keyframed_schema(cls) -> tuple[type[Strict], type[Strict]]:
    """``(Keyframe, Schema)`` for a source class: the table of one keyframe (``t`` and the
    class's ``keyframe_keys``, each optional, typed as in the source's table) and the source's
    table with the optional ``keyframes`` list added."""
    import typing

    from pydantic import create_model

    hints = typing.get_type_hints(cls.Schema, include_extras=True)
    base = cls.Schema.model_fields
    keys = cls.keyframe_keys
    fields = {"t": (NonNegFloat, Field(description="Time of the keyframe [s] since the start of the run (step x dt)."))}
    for k in keys:
        fields[k] = (hints[k] | None, Field(default=None, description=f"{base[k].description} (at time t)"))
    keyframe = create_model(f"{cls.__name__}Keyframe", __base__=Strict, __module__=cls.__module__, **fields)
    keyframe.__doc__ = f"One keyframe of a {cls.type_name} source: its time and values of {', '.join(keys)}."

    def check(v):
        return None if v is None else check_keyframes(v, keys)

    doc = (
        f"Keyframes `[{{t = 0.0, {keys[0]} = ...}}, {{t = ..., {keys[0]} = ...}}, ...]`: at least two, each a time `t` [s] "
        f"since the start of the run (strictly increasing) and the same keys among {', '.join(keys)}. Those keys then "
        "follow the keyframes during the run, linearly in time between two, holding the first keyframe's values before "
        "it and the last's after it; the table's own values of them are what the scene is drawn with."
    )
    schema = create_model(
        cls.Schema.__name__,
        __base__=cls.Schema,
        __module__=cls.__module__,
        __validators__={"_keyframes": field_validator("keyframes")(check)},
        keyframes=(list[keyframe] | None, Field(default=None, description=doc)),
    )
    schema.__doc__ = cls.Schema.__doc__
    return keyframe, schema


def check_keyframes(frames: list, keys: tuple[str, ...]) -> list:
    """``frames`` (validated keyframe tables) unchanged, or ValueError naming what is wrong:
    fewer than two, times not strictly increasing, no key to change, or not the same keys in each."""
    if len(frames) < 2:
        raise ValueError(f"give at least two keyframes (got {len(frames)}); a value that does not change is set by the key itself")
    for i in range(1, len(frames)):
        if not frames[i].t > frames[i - 1].t:
            raise ValueError(f"keyframe times must increase strictly: keyframes[{i}].t = {frames[i].t} is not after keyframes[{i - 1}].t = {frames[i - 1].t}")
    given = [tuple(k for k in keys if getattr(f, k) is not None) for f in frames]
    if not given[0]:
        raise ValueError(f"keyframes[0] gives no key to change besides t; allowed keys: {', '.join(keys)}")
    for i, g in enumerate(given[1:], 1):
        if g != given[0]:
            raise ValueError(f"every keyframe must give the same keys: keyframes[0] gives {', '.join(given[0])}, keyframes[{i}] gives {', '.join(g) or 'none'}")
    return frames


class Source(abc.ABC):
    """Base class of a static field source: ``field`` [T] and ``gradient`` [T/m] at points [m].

    A source type is declared once, by one subclass that carries everything about it:

    * ``type_name``: its scene-file name (``[[sources]] type = "..."``); naming it registers the
      class in :data:`SOURCE_CLASSES`, which the scene schema and its reference are built from;
    * ``Schema``: its scene table (a :class:`warpmag.schema.Strict` pydantic model whose keys
      are the constructor's arguments plus ``type``);
    * ``kind``: its ``KIND_*`` code in ``warpmag.kernels.fields``, where its device function is
      dispatched on;
    * ``record_layout``: the attribute names whose values, concatenated, make its device record
      (at most ``SOURCE_STRIDE`` floats, read in this order by its device function);
    * ``_eval``: its float64 host field and gradient (the reference for the device);
    * ``primitives``: how the renderer and the USD exporter draw it;
    * ``keyframe_keys``: the keys a scene may change over time with ``keyframes`` (only keys
      whose record slots are affine in them, so that interpolating the records interpolates the
      keys); registering the class adds the optional ``keyframes`` list to its ``Schema`` and
      sets ``Keyframe``, the table of one keyframe (``t`` and those keys).

    docs/user-guide.md ("Adding a field source") walks through adding one.
    """

    kind: ClassVar[int] = -1
    type_name: ClassVar[str | None] = None
    Schema: ClassVar[type[Strict]]
    record_layout: ClassVar[tuple[str, ...]] = ()
    keyframe_keys: ClassVar[tuple[str, ...]] = ()
    Keyframe: ClassVar[type[Strict] | None] = None

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        name = cls.__dict__.get("type_name")
        if name is None:
            return
        if name in SOURCE_CLASSES:
            raise TypeError(f"source type {name!r} is declared twice ({SOURCE_CLASSES[name].__name__}, {cls.__name__})")
        tag = cls.Schema.model_fields["type"].annotation.__args__[0]
        if tag != name:
            raise TypeError(f"{cls.__name__}.Schema's type tag {tag!r} differs from type_name {name!r}")
        if cls.keyframe_keys:
            cls.Keyframe, cls.Schema = _keyframed_schema(cls)
        SOURCE_CLASSES[name] = cls

    @classmethod
    def from_schema(cls, spec: Strict) -> Source:
        """Build from a validated scene table (an instance of ``cls.Schema``), as it is at no
        particular time: the table's own values, its keyframes left out (see :class:`KeyframeTrack`)."""
        return cls(**spec.model_dump(exclude={"type", "keyframes"}))

    def field(self, points) -> np.ndarray:
        """Flux density B [T] at ``points`` (N, 3) [m]; returns (N, 3) float64."""
        return self._eval(_as_points(points), want_grad=False)[0]

    def gradient(self, points) -> np.ndarray:
        """Gradient G[n, i, j] = dB_i/dx_j [T/m] at ``points`` (N, 3) [m]; returns (N, 3, 3) float64."""
        return self._eval(_as_points(points), want_grad=True)[1]

    def field_and_gradient(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Both B (N, 3) [T] and G (N, 3, 3) [T/m] in one pass."""
        return self._eval(_as_points(points), want_grad=True)

    @abc.abstractmethod
    def _eval(self, p: np.ndarray, want_grad: bool):
        """Return (B (N, 3), G (N, 3, 3) or None) at world points ``p`` (N, 3) [m]."""

    def _record(self) -> np.ndarray:
        """The source's float record for the device: the values of ``record_layout``, in order."""
        if not self.record_layout:
            raise TypeError(f"{type(self).__name__} has no device record")
        return np.concatenate([np.atleast_1d(np.asarray(getattr(self, name), dtype=np.float64)) for name in self.record_layout])

    def primitives(self, plate_size) -> list[Primitive]:
        """The solids this source is drawn as (none by default); ``plate_size`` [m] scales
        drawings of sources that have no size of their own."""
        return []

    def sources(self) -> list[Source]:
        """The elementary sources this one is made of (itself for a single source)."""
        return [self]


def _pole(direction) -> np.ndarray:
    """Unit vector along ``direction``, or zeros for a zero vector (no pole to draw)."""
    d = np.asarray(direction, dtype=np.float64)
    n = np.linalg.norm(d)
    return d / n if n > 0 else np.zeros(3)


@dataclass(init=False)
class CuboidMagnet(Source):
    """Uniformly magnetised cuboid (as magpylib's ``Cuboid``).

    Args:
        center: centre [m], (3,).
        dimensions: full edge lengths [m] along the body x, y, z axes, (3,).
        polarization: J = mu0 M [T], a 3-vector **in the body frame** (magpylib's convention: it
            turns with the magnet).
        rotation: optional Warp ``(x, y, z, w)`` quaternion, body to world.
    """

    center: np.ndarray
    dimensions: np.ndarray
    polarization: np.ndarray
    rotation: np.ndarray
    kind = _kf.KIND_CUBOID
    type_name = "cuboid"
    keyframe_keys = ("center", "polarization")
    record_layout = ("center", "rotation", "half_dimensions", "polarization")

    class Schema(Strict):
        """Uniformly magnetized box (a bar magnet)."""

        type: Literal["cuboid"]
        """Type tag."""
        center: Vec3
        """Centre [m]."""
        dimensions: tuple[PositiveFloat, PositiveFloat, PositiveFloat]
        """Full edge lengths along the box's local x, y, z [m]."""
        polarization: Vec3
        """Magnetic polarization J = mu0 M in the box's local frame [T]."""
        rotation: Quat | None = None
        """Orientation, a unit quaternion (x, y, z, w; norm 1 to 1e-3), local to world; ``None`` is the identity."""

    def __init__(self, center, dimensions, polarization, rotation=None):
        self.center = _vec3(center, "center")
        self.dimensions = _vec3(dimensions, "dimensions")
        if np.any(self.dimensions <= 0.0):
            raise ValueError("cuboid dimensions must be positive")
        self.polarization = _vec3(polarization, "polarization")
        q = np.array([0.0, 0.0, 0.0, 1.0]) if rotation is None else np.asarray(rotation, dtype=np.float64)
        if q.shape != (4,) or np.linalg.norm(q) == 0.0:
            raise ValueError("rotation must be an (x, y, z, w) quaternion")
        self.rotation = q / np.linalg.norm(q)

    @property
    def half_dimensions(self) -> np.ndarray:
        """Half edge lengths [m]."""
        return 0.5 * self.dimensions

    def _eval(self, p, want_grad):
        rot = quat_to_matrix(self.rotation)
        loc = (p - self.center) @ rot  # R^T (p - c)
        half = 0.5 * self.dimensions
        b = np.zeros_like(loc)
        g = np.zeros((loc.shape[0], 3, 3))
        for axis, perm in ((0, (1, 2, 0)), (1, (2, 0, 1)), (2, (0, 1, 2))):
            j = self.polarization[axis]
            if j == 0.0:
                continue
            perm = list(perm)
            h, gg = _cuboid_core_z(loc[:, perm], half[perm])
            b[:, perm] += j * h
            g[np.ix_(np.arange(loc.shape[0]), perm, perm)] += j * gg
        bw = b @ rot.T
        gw = rot[None] @ g @ rot.T[None] if want_grad else None
        return bw, gw

    def primitives(self, plate_size):
        pole = quat_rotate(self.rotation, _pole(self.polarization))
        return [Primitive("box", self.center, self.rotation, self.half_dimensions, "magnet", pole)]


@dataclass(init=False)
class CylinderMagnet(Source):
    """Axially magnetised solid cylinder: ``center`` [m], unit ``axis``, ``diameter``, ``height`` [m].

    ``polarization`` J = mu0 M [T] is a scalar along ``axis``. By the Amperian equivalence the
    B-field (inside and outside) is that of a current sheet with n I = M, so this shares the
    solenoid's formula with B0 = J.
    """

    center: np.ndarray
    axis: np.ndarray
    diameter: float
    height: float
    polarization: float
    kind = _kf.KIND_SHEET
    type_name = "cylinder"
    keyframe_keys = ("center", "polarization")
    record_layout = ("center", "axis", "radius", "half_height", "polarization")

    class Schema(Strict):
        """Axially magnetized cylinder."""

        type: Literal["cylinder"]
        """Type tag."""
        center: Vec3
        """Centre [m]."""
        axis: Vec3
        """Cylinder axis (normalised on load)."""
        diameter: PositiveFloat
        """Diameter [m]."""
        height: PositiveFloat
        """Height along the axis [m]."""
        polarization: FiniteFloat
        """Polarization along ``axis`` [T]."""

        _axis = field_validator("axis")(lambda cls, v: nonzero(v, "axis"))

    def __init__(self, center, axis, diameter, height, polarization):
        self.center = _vec3(center, "center")
        self.axis = _unit(axis, "axis")
        self.diameter = _positive(diameter, "diameter")
        self.height = _positive(height, "height")
        self.polarization = float(polarization)

    @property
    def radius(self) -> float:
        """Radius [m]."""
        return 0.5 * self.diameter

    @property
    def half_height(self) -> float:
        """Half height [m]."""
        return 0.5 * self.height

    def _eval(self, p, want_grad):
        rel = p - self.center
        z = rel @ self.axis
        rho = np.linalg.norm(rel - z[:, None] * self.axis[None, :], axis=1)
        comps = _sheet_cyl(0.5 * self.diameter, 0.5 * self.height, self.polarization, rho, z, want_grad)
        return _axisymmetric_to_world(rel, self.axis, *comps, want_grad)

    def primitives(self, plate_size):
        pole = self.axis * np.sign(self.polarization)
        return [Primitive("cylinder", self.center, quat_z_to(self.axis), (self.radius, self.half_height), "magnet", pole)]


@dataclass(init=False)
class CurrentLoop(Source):
    """Circular current loop: ``center`` [m], unit ``normal``, ``radius`` [m], ``current`` [A].

    Positive current circulates right-handed about ``normal`` (B at the centre is along +normal,
    magnitude mu0 I / (2 R)). Exact, via complete elliptic integrals (see ``_loop_cyl``).
    """

    center: np.ndarray
    normal: np.ndarray
    radius: float
    current: float
    kind = _kf.KIND_LOOP
    type_name = "loop"
    keyframe_keys = ("center", "current")
    record_layout = ("center", "normal", "radius", "current")

    class Schema(Strict):
        """Circular current loop; positive current circulates right-handed about ``normal``."""

        type: Literal["loop"]
        """Type tag."""
        center: Vec3
        """Centre [m]."""
        normal: Vec3
        """Normal of the loop plane (any length)."""
        radius: PositiveFloat
        """Radius [m]."""
        current: FiniteFloat
        """Current [A]."""

        _normal = field_validator("normal")(lambda cls, v: nonzero(v, "normal"))

    def __init__(self, center, normal, radius, current):
        self.center = _vec3(center, "center")
        self.normal = _unit(normal, "normal")
        self.radius = _positive(radius, "radius")
        self.current = float(current)

    def _eval(self, p, want_grad):
        rel = p - self.center
        z = rel @ self.normal
        rho = np.linalg.norm(rel - z[:, None] * self.normal[None, :], axis=1)
        pref = MU_0 * self.current / (np.pi * self.radius)
        comps = _loop_cyl(self.radius, pref, rho, z)
        return _axisymmetric_to_world(rel, self.normal, *comps, want_grad)

    def primitives(self, plate_size):
        # the loop has no physical wire radius: drawn 5 % of its radius thick
        return [Primitive("torus", self.center, quat_z_to(self.normal), (self.radius, 0.05 * self.radius), "copper")]


SOLENOID_DRAWN_TURNS = 10
"""A solenoid (a current sheet in the physics) is drawn as this many spaced turns, so a plate
through the coil stays visible inside it."""


@dataclass(init=False)
class Solenoid(Source):
    """Finite solenoid as the **exact finite current sheet** (not a stack of loops).

    ``center`` [m], unit ``axis``, ``radius`` [m], ``length`` [m], ``turns`` (count) and
    ``current`` [A] per turn; the sheet carries the surface current n I = turns·current/length
    [A/m], right-handed about ``axis``. Field: Derby & Olbert (Am. J. Phys. 78, 2010) with
    Bulirsch's cel; it equals the limit of ``turns`` loops smeared uniformly over the length, and
    a stack of ``turns`` discrete loops approaches it away from the windings as O(1/turns^2).
    """

    center: np.ndarray
    axis: np.ndarray
    radius: float
    length: float
    turns: float
    current: float
    kind = _kf.KIND_SHEET
    type_name = "solenoid"
    keyframe_keys = ("center", "current")
    record_layout = ("center", "axis", "radius", "half_length", "sheet_b0")

    class Schema(Strict):
        """Air-core coil of ``turns`` turns, right-handed about ``axis``."""

        type: Literal["solenoid"]
        """Type tag."""
        center: Vec3
        """Centre [m]."""
        axis: Vec3
        """Axis direction (any length; normalised on load)."""
        radius: PositiveFloat
        """Radius [m]."""
        length: PositiveFloat
        """Length along the axis [m]."""
        turns: Annotated[int, Field(gt=0)]
        """Number of turns."""
        current: FiniteFloat
        """Current [A]."""

        _axis = field_validator("axis")(lambda cls, v: nonzero(v, "axis"))

    def __init__(self, center, axis, radius, length, turns, current):
        self.center = _vec3(center, "center")
        self.axis = _unit(axis, "axis")
        self.radius = _positive(radius, "radius")
        self.length = _positive(length, "length")
        self.turns = _positive(turns, "turns")
        self.current = float(current)

    @property
    def sheet_b0(self) -> float:
        """mu0 n I [T], the field deep inside an infinitely long version of this solenoid."""
        return MU_0 * self.turns * self.current / self.length

    @property
    def half_length(self) -> float:
        """Half length [m]."""
        return 0.5 * self.length

    def _eval(self, p, want_grad):
        rel = p - self.center
        z = rel @ self.axis
        rho = np.linalg.norm(rel - z[:, None] * self.axis[None, :], axis=1)
        comps = _sheet_cyl(self.radius, 0.5 * self.length, self.sheet_b0, rho, z, want_grad)
        return _axisymmetric_to_world(rel, self.axis, *comps, want_grad)

    def primitives(self, plate_size):
        r, length, turns = self.radius, self.length, SOLENOID_DRAWN_TURNS
        w = min(0.06 * r, 0.25 * length / turns)  # drawn wire half thickness
        q = quat_z_to(self.axis)
        return [
            Primitive("tube", self.center + self.axis * length * ((k + 0.5) / turns - 0.5), q, (r + w, r - w, w), "copper")
            for k in range(turns)
        ]


@dataclass(init=False)
class Wire(Source):
    """Finite straight wire from ``start`` to ``end`` [m] carrying ``current`` [A] from start to end.

    Biot–Savart in the form of Hanson & Hirshman (Phys. Plasmas 9, 2002):
    B = mu0 I/(4 pi) * 2 L (R_i + R_f) / (R_i R_f ((R_i + R_f)^2 - L^2)) * (û × (x - start)),
    with (R_i + R_f)^2 - L^2 = (R_i + R_f + L) * Δ and Δ = (R_i - s_i) + (R_f - s_f) summed from two
    non-negative parts (s_i, s_f the projections on the wire), each written as d^2/(R + s) when
    s > 0. Points on the segment return zeros. The gradient of an open segment has a
    non-zero antisymmetric part (current is not conserved at its ends); a closed chain does not.
    ``radius`` [m] is the conductor's, for drawing (and the scene's capsule collider): the field
    is that of a line current.
    """

    start: np.ndarray
    end: np.ndarray
    current: float
    radius: float
    kind = _kf.KIND_WIRE
    type_name = "wire"
    keyframe_keys = ("current",)  # the ends stay: they are also the wire's capsule collider
    record_layout = ("start", "end", "current")

    class Schema(Strict):
        """Straight conductor from ``start`` to ``end`` carrying ``current`` [A] in that direction."""

        type: Literal["wire"]
        """Type tag."""
        start: Vec3
        """Start point [m]."""
        end: Vec3
        """End point [m]."""
        current: FiniteFloat
        """Current [A]."""
        radius: PositiveFloat = 1.0e-3
        """Conductor radius [m]: drawn, and a collider where contacts are on."""

        @model_validator(mode="after")
        def _length(self):
            if self.start == self.end:
                raise ValueError("wire start and end must differ")
            return self

    def __init__(self, start, end, current, radius=1.0e-3):
        self.start = _vec3(start, "start")
        self.end = _vec3(end, "end")
        self.current = float(current)
        self.radius = _positive(radius, "radius")
        if np.linalg.norm(self.end - self.start) == 0.0:
            raise ValueError("wire start and end must differ")

    def _eval(self, p, want_grad):
        lvec = self.end - self.start
        length = np.linalg.norm(lvec)
        u = lvec / length
        r1 = p - self.start
        r2 = p - self.end
        ri = np.linalg.norm(r1, axis=1)
        rf = np.linalg.norm(r2, axis=1)
        cr = np.cross(u[None, :], r1)
        d2 = np.einsum("ni,ni->n", cr, cr)
        si = r1 @ u
        sf = -(r2 @ u)
        with np.errstate(divide="ignore", invalid="ignore"):
            pi_ = np.where(si > 0.0, d2 / (ri + si), ri - si)
            pf_ = np.where(sf > 0.0, d2 / (rf + sf), rf - sf)
        delta = pi_ + pf_
        ssum = ri + rf
        ok = (delta > 0.0) & (ri > 0.0) & (rf > 0.0)
        den = np.where(ok, ri * rf * (ssum + length) * delta, 1.0)
        f = np.where(ok, 2.0 * length * ssum / den, 0.0)
        k = MU_0 * self.current / (4.0 * np.pi)
        b = k * f[:, None] * cr
        if not want_grad:
            return b, None
        ris = np.where(ok, ri, 1.0)
        rfs = np.where(ok, rf, 1.0)
        dels = np.where(ok, delta, 1.0)
        common = 2.0 * ssum / ((ssum + length) * dels)
        dfi = -f * (rf / (ssum * ris) + common)
        dff = -f * (ri / (ssum * rfs) + common)
        gradf = (dfi / ris)[:, None] * r1 + (dff / rfs)[:, None] * r2
        ux = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
        grad = k * (f[:, None, None] * ux[None] + cr[:, :, None] * gradf[:, None, :])
        grad[~ok] = 0.0
        return b, grad

    def primitives(self, plate_size):
        a, b = self.start, self.end
        return [Primitive("cylinder", 0.5 * (a + b), quat_z_to(b - a), (self.radius, 0.5 * float(np.linalg.norm(b - a))), "copper")]


@dataclass(init=False)
class Dipole(Source):
    """Point dipole of moment ``moment`` [A·m²] at ``center`` [m].

    B = mu0/(4 pi r^3) (3 (m·r̂) r̂ - m); G_ij = 3 mu0/(4 pi r^5) [m_i r_j + m_j r_i + (m·r) δ_ij
    - 5 (m·r) r_i r_j / r^2]. The singular point r = 0 returns zeros.
    """

    center: np.ndarray
    moment: np.ndarray
    kind = _kf.KIND_DIPOLE
    type_name = "dipole"
    keyframe_keys = ("center", "moment")
    record_layout = ("center", "moment")

    class Schema(Strict):
        """Point dipole."""

        type: Literal["dipole"]
        """Type tag."""
        center: Vec3
        """Centre [m]."""
        moment: Vec3
        """Moment [A m^2]."""

    def __init__(self, center, moment):
        self.center = _vec3(center, "center")
        self.moment = _vec3(moment, "moment")

    def _eval(self, p, want_grad):
        r = p - self.center
        r2 = np.einsum("ni,ni->n", r, r)
        ok = r2 > 0.0
        r2s = np.where(ok, r2, 1.0)
        inv_r = 1.0 / np.sqrt(r2s)
        inv_r3 = inv_r / r2s
        mr = r @ self.moment
        k = MU_0 / (4.0 * np.pi)
        b = k * (3.0 * (mr / r2s)[:, None] * r - self.moment[None, :]) * inv_r3[:, None]
        b[~ok] = 0.0
        if not want_grad:
            return b, None
        m = self.moment[None, :, None]
        c = 3.0 * k * inv_r3 / r2s
        grad = c[:, None, None] * (
            m * r[:, None, :]
            + r[:, :, None] * self.moment[None, None, :]
            + mr[:, None, None] * np.eye(3)[None]
            - 5.0 * (mr / r2s)[:, None, None] * r[:, :, None] * r[:, None, :]
        )
        grad[~ok] = 0.0
        return b, grad

    def primitives(self, plate_size):
        # a point has no size: drawn as a ball of 2.5 % of the plate
        return [Primitive("sphere", self.center, (0.0, 0.0, 0.0, 1.0), (0.025 * min(plate_size),), "magnet", _pole(self.moment))]


@dataclass(init=False)
class UniformField(Source):
    """Spatially uniform flux density ``B`` [T]; gradient zero. Not drawn."""

    B: np.ndarray
    kind = _kf.KIND_UNIFORM
    type_name = "uniform"
    keyframe_keys = ("B",)
    record_layout = ("B",)

    class Schema(Strict):
        """Uniform applied field."""

        type: Literal["uniform"]
        """Type tag."""
        B: Vec3
        """Flux density [T]."""

    def __init__(self, B):
        self.B = _vec3(B, "B")

    def _eval(self, p, want_grad):
        b = np.broadcast_to(self.B, p.shape).copy()
        return b, (np.zeros((p.shape[0], 3, 3)) if want_grad else None)


@dataclass(init=False)
class MagnetizedSphere(Source):
    """Uniformly magnetised sphere (as magpylib's ``Sphere``): ``center`` [m], ``diameter`` [m],
    ``polarization`` J = mu0 M [T] (a 3-vector; a sphere's field does not depend on its rotation).

    Outside, exactly the field of a point dipole of moment m = M V = J (4/3 pi R^3) / mu0 at the
    centre; inside (r < R) the uniform B = 2/3 J (H = -M/3, demagnetization factor 1/3) with zero
    gradient. On the surface B jumps (its normal part is continuous).
    """

    center: np.ndarray
    diameter: float
    polarization: np.ndarray
    kind = _kf.KIND_SPHERE
    type_name = "sphere"
    keyframe_keys = ("center", "polarization")
    record_layout = ("center", "polarization", "radius")

    class Schema(Strict):
        """Uniformly magnetized sphere (a ball magnet)."""

        type: Literal["sphere"]
        """Type tag."""
        center: Vec3
        """Centre [m]."""
        diameter: PositiveFloat
        """Diameter [m]."""
        polarization: Vec3
        """Magnetic polarization J = mu0 M [T]: outside, the field of a point dipole of moment J V / mu0; inside, 2/3 J."""

    def __init__(self, center, diameter, polarization):
        self.center = _vec3(center, "center")
        self.diameter = _positive(diameter, "diameter")
        self.polarization = _vec3(polarization, "polarization")

    @property
    def radius(self) -> float:
        """Radius [m]."""
        return 0.5 * self.diameter

    @property
    def moment(self) -> np.ndarray:
        """The equivalent point dipole's moment M V [A·m²]."""
        return self.polarization * (4.0 / 3.0 * np.pi * self.radius**3 / MU_0)

    def _eval(self, p, want_grad):
        b, g = Dipole(self.center, self.moment)._eval(p, want_grad)
        rel = p - self.center
        inside = np.einsum("ni,ni->n", rel, rel) < self.radius**2
        b[inside] = (2.0 / 3.0) * self.polarization
        if want_grad:
            g[inside] = 0.0
        return b, g

    def primitives(self, plate_size):
        return [Primitive("sphere", self.center, (0.0, 0.0, 0.0, 1.0), (self.radius,), "magnet", _pole(self.polarization))]


# ----------------------------------------------------------------------------------------------
# keyframes: sources that move or change over time
# ----------------------------------------------------------------------------------------------


class KeyframeTrack:
    """A source's keyframes: its values of some keys at increasing times, linear in between.

    Args:
        cls: the source class.
        params: the source's own keys (its scene table without ``type`` and ``keyframes``).
        frames: the keyframes, each a dict with ``t`` [s] and the same keyed values.

    Attributes:
        times: (K,) float64 [s].
        keys: the keys the keyframes set.
        records: (K, ``SOURCE_STRIDE``) float64, the source's device record at each keyframe.
    """

    def __init__(self, cls: type[Source], params: dict, frames: list[dict]):
        self.cls = cls
        self.params = dict(params)
        self.keys = tuple(k for k in cls.keyframe_keys if frames[0].get(k) is not None)
        self.times = np.array([float(f["t"]) for f in frames], dtype=np.float64)
        self.values = {k: np.array([np.atleast_1d(np.asarray(f[k], dtype=np.float64)) for f in frames]) for k in self.keys}
        self.records = np.zeros((len(frames), SOURCE_STRIDE), dtype=np.float64)
        for i, f in enumerate(frames):
            rec = cls(**{**self.params, **{k: f[k] for k in self.keys}})._record()
            self.records[i, : rec.size] = rec

    def values_at(self, t: float) -> dict:
        """The keyed values at time ``t`` [s] (float64, ``np.interp``: held outside the keyframes)."""
        out = {}
        for k, v in self.values.items():
            x = np.array([np.interp(float(t), self.times, v[:, c]) for c in range(v.shape[1])])
            out[k] = float(x[0]) if np.ndim(self.params.get(k)) == 0 else x
        return out

    def source_at(self, t: float) -> Source:
        """The source as it is at time ``t`` [s] (host float64)."""
        return self.cls(**{**self.params, **self.values_at(t)})


class Superposition(Source):
    """Sum of sources; empty means B = 0. ``to_device`` packs it for kernels.

    ``tracks`` maps a source's index (in :meth:`sources` order) to its :class:`KeyframeTrack`:
    those sources change over time (:meth:`at_time` on the host; on the device the records are
    rewritten each step from the keyframes, :class:`DeviceKeyframes`). The sources themselves
    are the ones given (for a keyframed source, the table's own values).
    """

    def __init__(self, sources=(), tracks: dict[int, KeyframeTrack] | None = None):
        flat: list[Source] = []
        for s in sources:
            flat.extend(s.sources())
        self._sources = flat
        self.tracks = dict(tracks or {})
        if any(not 0 <= i < len(flat) for i in self.tracks):
            raise ValueError(f"keyframe tracks of sources {sorted(self.tracks)} for {len(flat)} sources")

    def at_time(self, t: float) -> Superposition:
        """The sources as they are at time ``t`` [s] (host float64; without tracks, the same sources)."""
        return Superposition([self.tracks[i].source_at(t) if i in self.tracks else s for i, s in enumerate(self._sources)])

    def sources(self) -> list[Source]:
        return list(self._sources)

    def __len__(self) -> int:
        return len(self._sources)

    def _eval(self, p, want_grad):
        b = np.zeros_like(p)
        g = np.zeros((p.shape[0], 3, 3)) if want_grad else None
        for s in self._sources:
            bs, gs = s._eval(p, want_grad)
            b += bs
            if want_grad:
                g += gs
        return b, g

    def _record(self):
        raise TypeError("a Superposition has no single record; pack() packs its sources one by one")

    def pack(self) -> tuple[np.ndarray, np.ndarray]:
        """Flat records: kinds (S,) int32 and data (S * SOURCE_STRIDE,) float32."""
        kinds = np.array([s.kind for s in self._sources], dtype=np.int32)
        data = np.zeros(len(self._sources) * SOURCE_STRIDE, dtype=np.float32)
        for i, s in enumerate(self._sources):
            rec = s._record()
            data[i * SOURCE_STRIDE : i * SOURCE_STRIDE + rec.size] = rec
        return kinds, data

    def to_device(self, device=None) -> DeviceField:
        """Pack into flat float32 device arrays for ``warpmag.kernels.fields``."""
        return DeviceField(self, device)


class DeviceField:
    """A :class:`Superposition` on a Warp device.

    Attributes:
        source_kind: wp.array[wp.int32], shape (source_count,), one of the ``KIND_*`` codes.
        source_data: wp.array[wp.float32], shape (source_count * SOURCE_STRIDE,), SI records.
        source_count: number of sources (0 is allowed and costs nothing in the loop).
        device: the Warp device.
    """

    def __init__(self, superposition: Superposition, device=None):
        import warp as wp

        kinds, data = superposition.pack()
        self.device = wp.get_device(device)
        self.source_count = int(kinds.size)
        self.source_kind = wp.array(kinds, dtype=wp.int32, device=self.device)
        self.source_data = wp.array(data, dtype=wp.float32, device=self.device)
        from warpmag.kernels.fields import field_points_kernel

        self.kernel = field_points_kernel(kinds)
        """B and G at points for this superposition's source kinds only (launch it with
        ``source_kind, source_data, source_count, points`` -> ``field, gradient``)."""
        tracks = getattr(superposition, "tracks", {})
        self.keyframes = DeviceKeyframes(tracks, self.device) if tracks else None
        """The keyframed sources' :class:`DeviceKeyframes` (``None``: a static field)."""

    def evaluate(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Evaluate B (N, 3) [T] and G (N, 3, 3) [T/m] at ``points`` (N, 3) [m] on the device (float32)."""
        import warp as wp

        p = _as_points(points)
        pts = wp.array(p.astype(np.float32), dtype=wp.vec3, device=self.device)
        b = wp.zeros(p.shape[0], dtype=wp.vec3, device=self.device)
        g = wp.zeros(p.shape[0], dtype=wp.mat33, device=self.device)
        wp.launch(
            self.kernel,
            dim=p.shape[0],
            inputs=[self.source_kind, self.source_data, self.source_count, pts],
            outputs=[b, g],
            device=self.device,
        )
        return b.numpy().astype(np.float64), g.numpy().astype(np.float64)


class DeviceKeyframes:
    """The keyframes of a superposition's time-dependent sources on a device.

    :meth:`animate` writes those sources' records in a :class:`DeviceField`'s ``source_data`` for
    the step on a device step counter (``kernels.fields.animate_source_records``: one launch,
    one thread per keyframed source, no host read), so a captured CUDA graph replays it.

    Attributes:
        source_count: number of keyframed sources.
        key_source: int32 (A,), each keyframed source's index in the superposition.
        key_offset: int32 (A + 1,), source a's keyframes are ``key_offset[a]`` to ``key_offset[a + 1] - 1``.
        key_time: float64 (sum K,) [s].
        key_record: float64 (sum K x ``SOURCE_STRIDE``,), each keyframe's whole record.
    """

    def __init__(self, tracks: dict[int, KeyframeTrack], device):
        import warp as wp

        order = sorted(tracks)
        self.device = wp.get_device(device)
        self.source_count = len(order)
        counts = [len(tracks[i].times) for i in order]
        self.key_source = wp.array(np.asarray(order, dtype=np.int32), dtype=wp.int32, device=self.device)
        self.key_offset = wp.array(np.concatenate([[0], np.cumsum(counts)]).astype(np.int32), dtype=wp.int32, device=self.device)
        self.key_time = wp.array(np.concatenate([tracks[i].times for i in order]), dtype=wp.float64, device=self.device)
        self.key_record = wp.array(np.concatenate([tracks[i].records.reshape(-1) for i in order]), dtype=wp.float64, device=self.device)

    def animate(self, field: DeviceField, clock, dt: float):
        """Write the keyframed sources' records of ``field`` for time ``clock[0] * dt`` [s]."""
        import warp as wp

        wp.launch(
            _kf.animate_source_records,
            dim=self.source_count,
            inputs=[self.key_source, self.key_offset, self.key_time, self.key_record, wp.float64(dt), clock],
            outputs=[field.source_data],
            device=self.device,
        )


def source_from_config(kind: str, params: dict) -> Source:
    """Build a source from a scene-file table.

    Args:
        kind: a source type's scene-file name, a key of :data:`SOURCE_CLASSES` ("cuboid", "wire", ...).
        params: keyword arguments with exactly the constructor names, e.g.
            ``{"center": [0, 0, 0], "normal": [0, 0, 1], "radius": 0.01, "current": 2.0}``.

    Raises:
        ValueError: unknown kind, or missing/unknown keys.
    """
    import inspect

    try:
        cls = SOURCE_CLASSES[kind]
    except KeyError:
        raise ValueError(f"unknown field source kind {kind!r}; expected one of {sorted(SOURCE_CLASSES)}") from None
    sig = inspect.signature(cls.__init__)
    names = [n for n in sig.parameters if n != "self"]
    required = {n for n in names if sig.parameters[n].default is inspect.Parameter.empty}
    unknown = set(params) - set(names)
    missing = required - set(params)
    if unknown or missing:
        raise ValueError(
            f"{kind}: unknown keys {sorted(unknown)}, missing keys {sorted(missing)}; expected {names}"
        )
    return cls(**params)
