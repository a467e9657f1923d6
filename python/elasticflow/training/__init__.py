"""Data and training: demonstrations on disk to a trained checkpoint.

It owns reading demonstrations (robomimic / LIBERO HDF5, :mod:`~elasticflow.training.demo_file`),
turning them into training chunks of ``K`` knots over a horizon ``T``
(:mod:`~elasticflow.training.chunks`) and the training loop
(:mod:`~elasticflow.training.train`: ``elasticflow train``, single process or DDP under
``torchrun``, EMA, resumable checkpoints). It may import :mod:`elasticflow.modeling` (the
networks and objectives it trains), :mod:`elasticflow.config`, :mod:`elasticflow.checks`,
:mod:`elasticflow.outputs`, :mod:`elasticflow._core`, h5py and PyTorch, never
:mod:`elasticflow.deploy` or :mod:`elasticflow.benchmark`.
"""
