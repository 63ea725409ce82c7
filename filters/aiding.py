"""The aiding sensors the INS filters fuse, declared once: :class:`Aiding` and its registry.

An aiding sensor is what a filter needs to fuse one measurement table: which columns it
reads, how they become a stream, what the filter assumes of its errors, and its
measurement model (innovation, ``H`` and ``R``).  Every table, record, recording and report
iterates over :data:`REGISTRY` (in registration order), so a new sensor is its sensor module
(``uavfusion.sensors``, the simulation) and one :func:`register` call beside its model in
:mod:`uavfusion.filters.gpsins`.

The GPS, baro and magnetometer have code of their own in the EKF's compiled kernel
(``kernel=True``); their assumed errors are named fields of
:class:`~uavfusion.filters.model.AssumedModel`.  A sensor without kernel code is fused by the
same EKF steps on the Python loop (:mod:`uavfusion.filters.ekf_loop`) and by the UKF; its
assumed errors are what its ``assume`` makes of its true params
(``AssumedModel.aiding[name]``).
"""

from collections.abc import Callable
from dataclasses import dataclass

REGISTRY = {}


@dataclass(frozen=True, kw_only=True)
class Aiding:
    """One aiding sensor as the INS filters fuse it.

    Attributes
    ----------
    name : the sensor's name (its measurement table's, its config table's).
    dim : the measurement's dimension, the degrees of freedom of its NIS.
    columns : the measurement table's columns the filters read besides ``t``.
    innovations : (dim,) names of the innovation columns of the estimates table.
    stream : ``table -> dict``: the stream a filter sees (``t`` and arrays), from the
        selected columns (``pipeline.fusion.load_streams``).
    values : ``(stream, flat) -> (v (m, *value_shape), v2 (m, 3) or (0, 3))``: the arrays
        a measurement ``i`` is formed from (``v[i]``, ``v2[i]``).
    value_shape : the shape of one ``v[i]``.
    measure : ``(steps, v_i, v2_i, late, z, H) -> consider``: fill the innovation ``z``
        (dim,) and rows ``H`` (dim, NS) at the state of the INS steps ``steps``
        (:class:`~uavfusion.filters.ins_steps.InsSteps`: ``x``, ``C``, ``w1``, ``flat``,
        ``origin_h``, ``assumed_of(name)``) for a measurement valid ``late`` seconds before
        it; returns the error
        state's ``(lo, hi)`` the update considers without correcting (Schmidt), or None.
    assume : ``params -> dict`` (params of the generation or None): the filter's assumed
        errors (``latency`` in s, and what ``noise`` reads); None for kernel sensors.
    noise : ``(assumed, scale_r) -> R`` (dim, dim); None for kernel sensors.
    notes : ``assumed -> [line]``: what a run fusing it should say of the assumed model
        (an error the model leaves out), or None.
    kernel : the EKF's compiled kernel fuses it.
    """

    name: str
    dim: int
    columns: tuple
    innovations: tuple
    stream: Callable
    values: Callable
    measure: Callable
    value_shape: tuple = ()
    assume: Callable | None = None
    noise: Callable | None = None
    notes: Callable | None = None
    kernel: bool = False

    def __post_init__(self):
        if len(self.innovations) != self.dim:
            raise ValueError(f"aiding sensor {self.name}: {len(self.innovations)} innovation "
                             f"names for dimension {self.dim}")


def register(aiding):
    """Add ``aiding`` (:class:`Aiding`) to the registry; returns it."""
    if aiding.name in REGISTRY:
        raise ValueError(f"aiding sensor {aiding.name} registered twice")
    REGISTRY[aiding.name] = aiding
    return aiding


def innovation_columns(names):
    """The first column of each sensor's innovations in a record of the sensors ``names``
    (a tuple, in registry order) and the total width: ``((0, 6, 7, ...), width)``."""
    at, w = [], 0
    for s in names:
        at.append(w)
        w += REGISTRY[s].dim
    return tuple(at), w
