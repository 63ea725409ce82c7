"""The experiment pipeline: truth flights, measurement generations, fusion runs, evaluation.

A run flows through the modules in this order (each stage reads and writes the store,
:mod:`uavfusion.datasets.store`):

* :mod:`~uavfusion.pipeline.truth` -- the truth simulation: a trajectory spec
  (:mod:`~uavfusion.pipeline.truth.spec`), its kinematic profile and body forces
  (:mod:`~uavfusion.pipeline.truth.trajectory`, numba kernels in
  :mod:`~uavfusion.pipeline.truth.kinematics`), the 6DoF integration
  (:mod:`~uavfusion.pipeline.truth.flight`) and the truth table in the store
  (:mod:`~uavfusion.pipeline.truth.simulate`).
* :mod:`~uavfusion.pipeline.importer` -- a real flight log into the store instead.
* :mod:`~uavfusion.pipeline.generate` -- sensor measurements of a truth, per seed.
* :mod:`~uavfusion.pipeline.fusion` -- one filter on one seed: its estimates table, with
  the errors and NEES of :mod:`~uavfusion.pipeline.estimation_errors`.
* :mod:`~uavfusion.pipeline.experiment` -- experiment files (trajectory, seeds, sensors,
  filters, evaluation); :mod:`~uavfusion.pipeline.montecarlo` runs their jobs on an
  executor.
* :mod:`~uavfusion.pipeline.evaluate` -- metrics tables over the stored runs (polars);
  :mod:`~uavfusion.pipeline.figures` -- their figures and HTML report;
  :mod:`~uavfusion.pipeline.detection` -- the gate as a fault detector (events, false
  alarms, time to detect).
* :mod:`~uavfusion.pipeline.recording` and :mod:`~uavfusion.pipeline.view` -- Rerun
  recordings and the viewer.
* :mod:`~uavfusion.pipeline.cli` -- the ``uavfusion`` command (imported by nothing here);
  :mod:`~uavfusion.pipeline.jsonout` (strict JSON) and
  :mod:`~uavfusion.pipeline.progress` (progress bars) serve it.
"""
