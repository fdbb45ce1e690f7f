"""Warp device code for warpmag: ``@wp.func`` and ``@wp.kernel`` only, no I/O and no host state.

Conventions (shared by every module in this package):

* Units are SI: metres, seconds, kilograms, tesla, A/m, A·m².
* The applied field is the flux density **B [T]**; a particle's field at its neighbours is
  computed as B too, and H = B / mu0 wherever H is needed (free space outside the particles).
* Quaternions are Warp's ``(x, y, z, w)`` and rotate **body to world**:
  ``v_world = wp.quat_rotate(q, v_body)``.
* A particle's semi-axes ``(a, b, c)`` with ``a >= b >= c`` lie along body x, y, z; the long
  axis is body x.
* Contact normals point from body A to body B; overlap depth is positive when the bodies
  interpenetrate.
"""
