"""Float64 references and test data, used by ``tests/``, ``benchmarks/`` and ``tools/``.

Nothing here runs in a step, and no production module imports this package
(``tests/test_layering.py`` checks it):

* ``dipole_sums``: O(N^2) dipole field, gradient, force and torque (Warp all-pairs kernel and
  float64 numpy sums);
* ``far_field_fft``: the float64 host FFT convolution on the cell lattice (scipy), reference of
  ``warpmag.lattice_fft``;
* ``magnets``: magnetic force and torque between uniformly magnetised ellipsoids (surface
  charges) and the charge-pair references;
* ``samples``: test layers of particles (``sample_plate_layer``).
"""
