"""Simulation: the one closed loop and what runs it.

- :mod:`.records` -- the loop's records: :class:`~.records.PlantModel` (static plant modes),
  :class:`~.records.SimConfig` (step, horizon, logging), :class:`~.records.Log`, :class:`~.records.RolloutResult`;
- :mod:`.physics` -- the run's record and one physics step of the plant under held inputs;
- :mod:`.rollout` -- :func:`~.rollout.rollout`, the closed loop for every plant mode, cable mode, controller and
  batch size, and :func:`~.rollout.simulate`, it jitted;
- :mod:`.metrics` -- the mission metrics of a log (and their streaming form inside the loop);
- :mod:`.batch` -- the loop vmapped over a batch of plants, gains, missions and schedules;
- :mod:`.executables` -- compiled programs kept on disk (``jax.export``), verified before use.
"""
