"""The truth simulation: from a trajectory spec to the 6DoF truth table in the store.

:mod:`~uavfusion.pipeline.truth.spec` (the TOML vocabulary) ->
:mod:`~uavfusion.pipeline.truth.trajectory` (phases, kinematic profile, body forces and
moments; its numba kernels in :mod:`~uavfusion.pipeline.truth.kinematics`) ->
:mod:`~uavfusion.pipeline.truth.flight` (6DoF rigid-body integration) ->
:mod:`~uavfusion.pipeline.truth.simulate` (truth and forces into the store, idempotently).
"""
