"""ElasticFlow: one-step, language-conditioned robot policies with elastic time horizons.

The real-time hot path is Rust (``elasticflow._core``), re-exported here:

- :func:`fourier_features` -- Gaussian Fourier features of scalar times.
- :func:`resample_chunk`, :class:`ChunkResampler` -- a chunk of ``K`` knots over a horizon ``T``
  turned into ``round(T * control_hz)`` control steps (natural cubic spline or linear).
- :func:`interpolate` -- the same interpolation evaluated at arbitrary times.
- :func:`horizon_labels` -- the elastic-horizon label of every demonstration step.
- :func:`jerk`, :class:`JerkAccumulator` -- the jerk metric, batch and streaming.
- :class:`ActionScheduler` -- the ring buffer between inference and the control tick.
- :class:`McapLogger` -- MCAP logging from a background writer thread.

Conventions (time, units, shapes) are those of the project's DESIGN.md.
"""

from elasticflow._core import (
    ActionScheduler,
    ChunkResampler,
    JerkAccumulator,
    McapLogger,
    __version__,
    fourier_features,
    horizon_labels,
    interpolate,
    jerk,
    resample_chunk,
)

__all__ = [
    "ActionScheduler",
    "ChunkResampler",
    "JerkAccumulator",
    "McapLogger",
    "__version__",
    "fourier_features",
    "horizon_labels",
    "interpolate",
    "jerk",
    "resample_chunk",
]
