"""Sensor error models: each sensor is a pure function ``(truth, params, rng) -> table``.

``truth`` is a dict of truth-table columns (numpy arrays), ``params`` a frozen params
dataclass in SI units, ``rng`` a :class:`numpy.random.Generator` owned by the caller; the
result is a dict of columns, one row per truth sample ("dense"), with the true error terms
beside the measurements where the model has them.

The error terms are composed from the pieces in :mod:`.noise`.  Noise densities follow
the Allan (IEEE Std 952) convention, the root of the two-sided PSD: a density ``N`` sampled
every ``dt`` gives a standard deviation ``N / sqrt(dt)`` and the Allan deviation of such a
white noise at tau = 1 s equals ``N``; a one-sided root PSD is ``sqrt(2) N`` (the IMU takes
either, ``noise_density_convention``).
"""

from collections.abc import Callable
from typing import NamedTuple


class SensorModel(NamedTuple):
    """What a sensor module declares as its ``MODEL`` (found by ``sensors.config``).

    ``params``: its frozen params dataclass; ``simulate``: ``(truth, params, rng) ->
    table``; ``presets``: name -> params values; ``rate_hz``: the rate a filter sees by
    default (None: every dense sample); ``order``: its place in the lists of sensors (the
    built-in ones first).  How its tables are stored (``datasets.schema``): ``columns``,
    those every table of it has (a log's too; the true error terms are extra);
    ``float32``, those stored as float32 (noise far above float32's resolution);
    ``fixed_point``, ``{column: rule}`` of those stored as integer counts of a step
    (:data:`uavfusion.datasets.schema.FIXED_POINT` says the rules)."""

    params: type
    simulate: Callable
    presets: dict = {}
    rate_hz: float | None = None
    order: int = 100
    columns: tuple = ("t",)
    float32: frozenset = frozenset()
    fixed_point: dict = {}
