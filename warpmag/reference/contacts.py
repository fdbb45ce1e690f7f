"""The contact stage's one-kernel variant: the reference of its pair-list pipeline.

``kernels.reference.eval_contact_ellipsoid`` is a thread per particle that walks its hash-grid
neighbours and evaluates every touching pair itself (each pair twice, once by each particle, on
the same canonical inputs), summing in query order: the design the pair-list pipeline
(``ContactStage.launch``: each pair once, then a gather in the same order) replaced. The two give
the same forces, torques, contact counts and histories bit for bit (tests/test_contacts.py,
tests/test_mass_scaling.py); ``benchmarks/bench_contacts.py`` times both.
"""

from __future__ import annotations

import types

import warp as wp

from warpmag.kernels import reference as kref

__all__ = ["one_kernel_launch", "use_one_kernel_contacts"]


def one_kernel_launch(stage, model, state, method: int | None = None):
    """``stage.launch`` by the one-kernel variant: reads last step's history lists, writes this
    step's into a second set, then copies it back."""
    common, track = stage.kernel_inputs(model, state, method)
    dev = model.device
    out = getattr(stage, "_one_kernel_lists", None)
    if out is None or out[0].shape != stage.history_partner.shape:
        out = (
            wp.full(stage.history_partner.shape, -1, dtype=wp.int32, device=dev),
            wp.zeros(stage.history_radius.shape, dtype=float, device=dev),
            wp.zeros(stage.history_normal.shape, dtype=wp.vec3, device=dev),
        )
        stage._one_kernel_lists = out
    wp.launch(
        kref.eval_contact_ellipsoid,
        dim=model.particle_count,
        inputs=common,
        outputs=[state.particle_f, state.particle_tau, stage.contact_count, *out, *track],
        device=dev,
    )
    wp.copy(stage.history_partner, out[0])
    wp.copy(stage.history_radius, out[1])
    wp.copy(stage.history_normal, out[2])


def use_one_kernel_contacts(stage):
    """Make ``stage`` (a ``ContactStage``) run the one-kernel variant from now on; returns it."""
    stage.launch = types.MethodType(one_kernel_launch, stage)
    return stage
