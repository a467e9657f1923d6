"""Old name of the Meta-World modules, which now live in :mod:`elasticflow.benchmark`.

``elasticflow.envs.metaworld`` and ``elasticflow.envs.instructions`` are aliases of
:mod:`elasticflow.benchmark.metaworld` and :mod:`elasticflow.benchmark.instructions`.
"""
