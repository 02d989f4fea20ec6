"""Training HMC: sample streams, the loop, its logs (torch; above :mod:`hmc_usd.data` and :mod:`hmc_usd.model`).

Modules (import them directly; this package imports nothing):

* :mod:`.dataset` — :class:`~.dataset.CharacterBank` (cached characters as torch tensors, their
  graph levels, posing) and :class:`~.dataset.RetargetSamples` (paired / self / unpaired / rest samples).
* :mod:`.user_data` — a studio's own UsdSkel library as samples (:class:`~.user_data.UserSamples`,
  :class:`~.user_data.MixedSamples`), for fine-tuning.
* :mod:`.loop` — :class:`~.loop.TrainConfig` and :func:`~.loop.train` (seeded, resumable; ``last.pt``,
  ``best.pt``, ``log.csv``, ``val.csv``, ``loss.png``).

``hmc-usd train`` (:mod:`hmc_usd.cli.train`) drives them.
"""
