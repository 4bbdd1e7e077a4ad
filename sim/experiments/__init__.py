"""The experiments: :mod:`~sim.experiments.reproduce` (the paper's experiment, in one
process), :mod:`~sim.experiments.demo` (the method as separate programs over Zenoh), their
:mod:`~sim.experiments.scenario` and :mod:`~sim.experiments.trace` types, the
:mod:`~sim.experiments.figures`, and the recording and live view of a run
(:mod:`~sim.experiments.foxglove_view`, :mod:`~sim.experiments.record`,
:mod:`~sim.experiments.viz`, :mod:`~sim.experiments.replay`)."""
