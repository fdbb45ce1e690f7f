"""Control: what changes during a run that is not the particles' state (Newton's sense).

The stages read the :class:`Control` in ``eval(model, state, control)``; nothing in it is written
by the step except what a time-dependent input writes for the step on the state's device step
counter ``state.clock``. Today that is the applied field: the sources' device records (a
:class:`~warpmag.fields.DeviceField`) and, for sources a scene moves or ramps with ``keyframes``,
their keyframes (:class:`~warpmag.fields.DeviceKeyframes`), which :meth:`Control.apply_field`
turns into the records of the current step on the device, so a captured CUDA graph replays
them. A scene without keyframes has a static field: :meth:`Control.apply_field` launches nothing.
"""

from __future__ import annotations

from .fields import DeviceField

__all__ = ["Control"]


class Control:
    """The applied field of a run and its time dependence.

    Args:
        field: the sources on the device (``None``: a scene without sources).
        dt: the time step [s]; the time of the step on ``state.clock`` is ``clock * dt``.

    Attributes:
        field: the :class:`~warpmag.fields.DeviceField` the field kernels read.
        dt: time step [s].
    """

    def __init__(self, field: DeviceField | None, dt: float):
        self.field = field
        self.dt = float(dt)

    @classmethod
    def from_model(cls, model, dt: float) -> Control:
        """The control of ``model``'s scene: its sources (with their keyframes) on the model's device."""
        scene = model.scene
        field = scene.field.to_device(model.device) if scene.sources else None
        return cls(field, dt)

    @property
    def time_dependent(self) -> bool:
        """Whether anything here changes with time (then the step advances ``state.clock``)."""
        return self.field is not None and self.field.keyframes is not None

    def apply_field(self, clock):
        """Write the keyframed sources' records for the step on ``clock`` (a device int32 (1,)
        array): one launch, none for a static field."""
        if self.time_dependent:
            self.field.keyframes.animate(self.field, clock, self.dt)
