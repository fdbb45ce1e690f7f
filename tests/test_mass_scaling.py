"""Selective mass scaling (``[contact] mass_scaling``): loaded contacts get their full Hertz stiffness.

The reference is Hertz's law: a column of spheres on the plate under a strong load rests with
each contact at the Hertz overlap of the weight above it, which the explicit step's stiffness
cap (``kernels.contact_law``) cannot give at this time step and mass scaling must.
"""

import numpy as np
import pytest

import warpmag
from warpmag.model import ellipsoid_mass_properties

from helpers import make_scene

R = 0.1e-3  # sphere radius [m]
G = 4.0e4  # load [m/s^2]: the bottom contacts' Hertz stiffness is ~4-20x the step's cap at 5e-6 s


def _column(device, count, scaling, steps, dt=5e-6):
    # ratio 0.8: every contact held under the cap, i.e. at its full Hertz stiffness
    extra = f"\n[contact]\nmass_scaling = {str(scaling).lower()}\nmass_scale_ratio = 0.8\n"
    scene = make_scene(dt=dt, lin=200.0, ang=200.0, drag=True, extra=extra)
    scene = scene.model_copy(update={"simulation": scene.simulation.model_copy(update={"gravity": (0.0, 0.0, -G)})})
    pos = [[0.0, 0.0, R + 2.0 * R * k] for k in range(count)]
    sim = warpmag.Simulation.from_arrays(scene, pos, [[0, 0, 0, 1]] * count, [[R, R, R]] * count, device=device)
    sim.step(steps)
    return sim


def _hertz_depth(scene, load, r_eff):
    e_star = scene.contact.youngs_modulus / (2.0 * (1.0 - scene.contact.poisson_ratio**2))
    return (load / (4.0 / 3.0 * e_star * np.sqrt(r_eff))) ** (2.0 / 3.0)


def test_column_of_spheres_rests_at_the_hertz_overlaps(device):
    """Five spheres stacked on the plate under 4e4 m/s^2: every overlap within 2 % of Hertz's with
    mass scaling; without it the capped springs sink the bottom contact far deeper."""
    count = 5
    scaled = _column(device, count, True, 12000)
    plain = _column(device, count, False, 12000)
    scene = scaled.scene
    _, mass, _ = ellipsoid_mass_properties(np.array([[R, R, R]]), scene.particles.density)
    w = float(mass[0]) * G
    # plate contact carries all five (R* = R), the sphere-sphere contact k carries count - k (R* = R / 2)
    want = [_hertz_depth(scene, count * w, R)] + [_hertz_depth(scene, (count - k) * w, R / 2) for k in range(1, count)]

    def depths(sim):
        z = sim.snapshot().positions[:, 2].astype(np.float64)
        return np.array([R - z[0]] + [2.0 * R - (z[k] - z[k - 1]) for k in range(1, count)])

    d_scaled, d_plain = depths(scaled), depths(plain)
    # float32 heights near 1e-3 m resolve 1e-10 m, 1e-4 of these overlaps (~1e-6 m)
    np.testing.assert_allclose(d_scaled, want, rtol=0.02)
    assert d_plain[0] > 1.5 * want[0], (d_plain, want)  # the cap is active at this step without scaling
    assert np.linalg.norm(scaled.snapshot().velocities) < 1e-4  # at rest
    s = scaled.solver.scaling.scale.numpy()
    assert s[0] > s[-1] > 1.0 and s.max() < scene.contact.max_mass_scale, s  # more load, more inertia
    assert np.all(np.isfinite(scaled.snapshot().positions))


def test_free_particle_keeps_its_mass(device):
    """With no contact the scale stays 1 and free fall is the unscaled step's, bit for bit."""
    runs = []
    for scaling in (False, True):
        extra = f"\n[contact]\nmass_scaling = {str(scaling).lower()}\n"
        scene = make_scene(dt=1e-4, plate=False, extra=extra)
        sim = warpmag.Simulation.from_arrays(scene, [[0.0, 0.0, 0.1]], [[0, 0, 0, 1]], [[0.5e-3, 0.2e-3, 0.1e-3]], device=device, velocities=[[0.01, 0.0, 0.2]])
        sim.step(300)
        runs.append(sim)
    np.testing.assert_array_equal(runs[0].snapshot().positions, runs[1].snapshot().positions)
    np.testing.assert_array_equal(runs[0].snapshot().velocities, runs[1].snapshot().velocities)
    assert runs[1].solver.scaling.scale.numpy()[0] == 1.0
    assert runs[0].solver.scaling is None  # off: not built


PILE = """
[simulation]
dt = 5e-6
steps = 100
linear_drag = 200.0
angular_drag = 300.0
gravity = [0.0, 0.0, -2000.0]

[plate]
size = [0.006, 0.006]

[particles]
count = 120

[[particles.shapes]]
a = [0.25e-3, 0.4e-3]
b = [0.05e-3, 0.08e-3]
c = [0.04e-3, 0.06e-3]

[strew]
x = [-1.0e-3, 1.0e-3]
y = [-1.0e-3, 1.0e-3]
height = [0.1e-3, 1.5e-3]

[contact]
mass_scaling = true

[physics]
magnetism = false
"""


@pytest.mark.parametrize("steps", [1500])
def test_scaled_pile_is_the_same_by_the_pipeline_and_the_one_kernel_reference(device, steps):
    """A pile under 200 g with mass scaling: the pair-list pipeline and the one-kernel gather give
    the same trajectory and the same scales, bit for bit, and some filings are scaled."""
    from warpmag.scene import parse_scene

    sims = []
    from warpmag.reference.contacts import use_one_kernel_contacts

    for reference in (False, True):
        sim = warpmag.Simulation(parse_scene(PILE, path="<test>"), device=device, seed=5)
        if reference:
            use_one_kernel_contacts(sim.solver.stages[0])
        sim.step(steps)
        sims.append(sim)
    a, b = sims
    np.testing.assert_array_equal(a.snapshot().positions, b.snapshot().positions)
    np.testing.assert_array_equal(a.snapshot().orientations, b.snapshot().orientations)
    sa, sb = a.solver.scaling.scale.numpy(), b.solver.scaling.scale.numpy()
    np.testing.assert_array_equal(sa, sb)
    assert (sa > 1.0).sum() >= 10 and (sa == 1.0).sum() >= 1, np.sort(sa)[::10]


def test_resume_restores_the_scales(device, tmp_path):
    """A resumed run with mass scaling repeats the uninterrupted one bit for bit (the scales are
    in the checkpoint)."""
    from warpmag.io.h5md import read_trajectory

    over = {"physics.magnetism": False, "contact.mass_scaling": True, "simulation.gravity": [0.0, 0.0, -3000.0]}

    def sim():
        return warpmag.Simulation(warpmag.load_scene("bar_magnet", overrides=over), particles=60, device=device, seed=0)

    full = sim()
    full.run(steps=160, progress=False, out_dir=tmp_path / "full", frames=8)
    part = sim()
    part.run(steps=160, progress=False, out_dir=tmp_path / "part", frames=8, stop_at=80)
    assert part.solver.scaling.scale.numpy().max() > 1.0  # the scales that must survive the restart
    res = warpmag.Simulation.resume(tmp_path / "part", device=device)
    res.run(progress=False, out_dir=tmp_path / "part")
    a = read_trajectory(tmp_path / "full" / "trajectory.h5")
    b = read_trajectory(tmp_path / "part" / "trajectory.h5")
    for k in ("position", "orientation"):
        np.testing.assert_array_equal(a[k], b[k])
    np.testing.assert_array_equal(full.solver.scaling.scale.numpy(), res.solver.scaling.scale.numpy())
