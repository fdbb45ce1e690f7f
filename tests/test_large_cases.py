"""The large benchmark cases (bar_magnet_1e6, the 1e7 scaling case) on the CPU: their construction
at reduced size with the same per-particle densities, and their capacity arithmetic at full size."""

import numpy as np
import pytest

from warpmag.bench import scaled_scene
from warpmag.contacts import ContactStage, check_list_capacity, hash_grid_dims
from warpmag.dipole import _GRID_CELLS_MAX, DipoleInteractions
from warpmag.magnetics import magnetic_domain
from warpmag.simulation import Simulation

INT32_MAX = 2**31 - 1


def test_scaled_scene_keeps_the_density():
    """The plate and strewing region grow with sqrt(N): filings per plate area stay the scene's."""
    base = scaled_scene("bar_magnet", 6000)
    for n in (1500, 1_000_000, 10_000_000):
        s = scaled_scene("bar_magnet", n)
        np.testing.assert_allclose(n / np.prod(s.plate.size), 6000 / np.prod(base.plate.size), rtol=1e-12)
        np.testing.assert_allclose(np.ptp(s.strew.x) * np.ptp(s.strew.y) / np.prod(s.plate.size), np.ptp(base.strew.x) * np.ptp(base.strew.y) / np.prod(base.plate.size), rtol=1e-12)


def test_the_1e6_case_at_reduced_size_runs_within_its_default_capacities(device):
    """bar_magnet at the 1e6 case's density on a small plate: every stage built as at 1e6, a few
    steps with finite states, no contact list grown or dropped (the defaults hold this density)."""
    sim = Simulation(scaled_scene("bar_magnet", 1500), device=device, seed=0)
    assert [s.name for s in sim.solver.stages] == ["magnetics", "contacts", "plate"]
    summary = sim.run(steps=3, progress=False)
    contacts = sim.solver.stages[1]
    assert summary.contact_overflow == 0 and contacts.growth_log == []
    assert contacts.neighbor_slots == ContactStage.neighbor_slots and contacts.pair_slots == ContactStage.pair_slots
    st = sim.state
    assert np.all(np.isfinite(st.positions)) and np.all(np.isfinite(st.moments))
    assert np.abs(st.moments).max() > 0  # the magnetics stage ran


@pytest.mark.parametrize("n", [1_000_000, 10_000_000])
def test_large_case_capacities_stay_in_int32(n):
    """At 1e6 and 1e7 filings every index the step computes fits int32: contact lists (n x slots),
    the contact and near-field hash grids (capped cell counts), and the magnetic lattice."""
    scene = scaled_scene("bar_magnet", n)
    a_max = max(float(np.max(sh.a)) for sh in scene.particles.shapes)
    check_list_capacity(n, max(ContactStage.neighbor_slots, ContactStage.pair_slots, ContactStage.history_slots))
    dims = hash_grid_dims(scene.plate.size, 2.0 * a_max)
    assert int(np.prod(dims)) <= 1 << 23
    cfg = scene.magnetics
    cell = cfg.cell_size or 4.0 * a_max * 3.0 / (2 * cfg.near_block + 1)

    class _Model:  # what magnetic_domain reads
        pass

    m = _Model()
    m.scene, m.particle_count = scene, n
    m.semi_axes_np = np.array([[a_max, a_max, a_max]])
    lo, hi = magnetic_domain(m, cell)
    dip = DipoleInteractions(cell_size=cell, far_field="fft", domain=(lo, hi), device="cpu")  # sizes only: nothing allocated
    assert int(np.prod(dip._dims)) < INT32_MAX
    gd = np.clip(dip._dims + 2, 2 * cfg.near_block + 2, dip.grid_dim_max)
    assert np.prod(gd) < INT32_MAX and _GRID_CELLS_MAX < INT32_MAX
