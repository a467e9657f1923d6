"""Deployment: an exported policy driving a robot at its control rate.

It owns the export format (:mod:`~elasticflow.deploy.export` writes it from a checkpoint:
TorchScript, ``torch.export`` or AOTInductor, with ``elasticflow.json`` metadata;
:mod:`~elasticflow.deploy.exported` loads it), the robot protocol
(:mod:`~elasticflow.deploy.robot`), the real-time runner -- the inference thread's
:mod:`~elasticflow.deploy.planner`, the control :mod:`~elasticflow.deploy.tick_loop`, what they
share (:mod:`~elasticflow.deploy.run_log`) and the :mod:`~elasticflow.deploy.runner` that
composes them -- reading and recovering MCAP logs
(:mod:`~elasticflow.deploy.logger`), and the synthetic-policy loop demo
(:mod:`~elasticflow.deploy.loop_demo`). The hot path under it is Rust (:mod:`elasticflow._core`).
It may import :mod:`elasticflow._core`, the base modules (:mod:`elasticflow.config`,
``checks``, ``outputs``, ``shipped``) and :mod:`elasticflow.modeling` (the network an export is
built from, the language encoder a loaded export embeds instructions with), never
:mod:`elasticflow.training` or :mod:`elasticflow.benchmark`: a deploy script loads no h5py,
no dataset code and no MuJoCo (``tests/test_layout.py`` imports this package in a fresh
interpreter and checks).
"""
