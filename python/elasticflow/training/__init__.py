"""Data and training: demonstrations on disk to a trained checkpoint.

It owns reading demonstrations (robomimic / LIBERO HDF5) into training chunks of ``K`` knots
over a horizon ``T`` (:mod:`~elasticflow.training.data`) and the training loop
(:mod:`~elasticflow.training.train`: ``elasticflow train``, single process or DDP under
``torchrun``, EMA, resumable checkpoints). It may import :mod:`elasticflow.modeling` (the
networks and objectives it trains), :mod:`elasticflow.config`, :mod:`elasticflow.user_input`,
:mod:`elasticflow._core`, h5py and PyTorch, never :mod:`elasticflow.deploy` or
:mod:`elasticflow.benchmark`.
"""
