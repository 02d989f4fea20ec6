"""The HMC network (torch only; never imports pxr or hmc_usd.usd).

Modules (import them directly; this package imports nothing so that
``import hmc_usd.model`` stays cheap):

* :mod:`.graph_tensors` — scipy CSR graphs / barycentric maps → torch
  (:class:`GraphLevel`, :func:`build_levels`, packing several characters).
* :mod:`.graph_conv` — :class:`MeanGraphConv` (the layer used) and the
  EdgeConv-like alternative kept for the benchmark.
* :mod:`.part_transforms` — 6D rotations, weighted centroids, weighted Kabsch.
* :mod:`.lbs` — differentiable LBS with rigid part handles.
* :mod:`.retarget_layer` — skinning predictor, pose encoder, pose decoder.
* :mod:`.hmc` — :class:`HMC`, :class:`HMCConfig`: the hierarchy and ablations.
* :mod:`.losses` — training losses and the varied level-weight schedule.

The training loop is :mod:`hmc_usd.training`; the toy characters of the tests are ``tests/toy.py``.
"""
