"""ElasticFlow: one-step, language-conditioned robot policies with elastic time horizons.

The real-time hot path is Rust (``elasticflow._core``), re-exported here:

- :func:`fourier_features` -- Gaussian Fourier features of scalar times.
- :func:`resample_chunk`, :class:`ChunkResampler` -- a chunk of ``K`` knots over a horizon ``T``
  turned into ``round(T * control_hz)`` control steps (natural cubic spline or linear).
- :func:`interpolate` -- the same interpolation evaluated at arbitrary times.
- :func:`interpolate_windows` -- a batch of windows of different lengths in one call.
- :func:`horizon_labels` -- the elastic-horizon label of every demonstration step;
  :func:`window_horizon_labels` -- the label at the start of each action window.
- :func:`jerk`, :class:`JerkAccumulator` -- the jerk metric, batch and streaming.
- :class:`ActionScheduler` -- the ring buffer between inference and the control tick.
- :class:`McapLogger` -- MCAP logging from a background writer thread.
- :class:`ControlTick` -- one control step: pop, clamp, jerk, log (two calls per tick).
- :class:`Ticker` -- the precise periodic timer of the control tick (sleep, then spin).

Deployment (imported on first use; they need PyTorch, ``pip install 'elasticflow[deploy]'``):

- :class:`RealtimeRunner`, :class:`RunReport` -- drive a :class:`Robot` with an exported policy.
- :class:`ExportedPolicy` -- an exported model file (``elasticflow export``), loaded.
- :class:`Robot`, :class:`Observation` -- the robot protocol.

The package, one subpackage per role (imports run one way, bottom to top):

- :mod:`elasticflow.modeling` -- what a policy is: networks, objectives, encoders, time and
  horizon embeddings, normalisation, checkpoints, in-process inference;
- :mod:`elasticflow.training` -- demonstrations to a trained checkpoint (``elasticflow train``);
- :mod:`elasticflow.deploy` -- an exported policy driving a robot: export format, loading, robot
  protocol, planner, tick loop, runner, logs (imports no training or benchmark code);
- :mod:`elasticflow.benchmark` -- Meta-World on MuJoCo: demonstrations, evaluation,
  ``elasticflow run``.

Conventions (time, units, shapes) are those of docs/design.md.
"""

from typing import Any

from elasticflow._core import (
    ActionScheduler,
    ChunkResampler,
    ControlTick,
    JerkAccumulator,
    McapLogger,
    Ticker,
    __version__,
    fourier_features,
    horizon_labels,
    interpolate,
    interpolate_windows,
    jerk,
    resample_chunk,
    window_horizon_labels,
)

__all__ = [
    "ActionScheduler",
    "ChunkResampler",
    "ControlTick",
    "ExportedPolicy",
    "JerkAccumulator",
    "McapLogger",
    "Observation",
    "RealtimeRunner",
    "Robot",
    "RunReport",
    "Ticker",
    "__version__",
    "fourier_features",
    "horizon_labels",
    "interpolate",
    "interpolate_windows",
    "jerk",
    "resample_chunk",
    "window_horizon_labels",
]

_LAZY = {
    "RealtimeRunner": "elasticflow.deploy.runner",
    "RunReport": "elasticflow.deploy.runner",
    "ExportedPolicy": "elasticflow.deploy.exported",
    "Robot": "elasticflow.deploy.robot",
    "Observation": "elasticflow.deploy.robot",
}


def __getattr__(name: str) -> Any:
    """Imports the deployment classes on first use (they pull in PyTorch)."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'elasticflow' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(module), name)
