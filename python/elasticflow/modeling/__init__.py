"""The policy model: what a trained ElasticFlow policy is, independent of how it was trained or
where it runs.

- networks: :mod:`~elasticflow.modeling.mlp` (:class:`MLPPolicy`, the residual FiLM-MLP of the
  shipped policy) and :mod:`~elasticflow.modeling.dit` (:class:`DiTPolicy`, the paper's DiT, for
  images and large models), both under :mod:`~elasticflow.modeling.base` (:class:`PolicyBase`,
  :class:`Context`);
- :mod:`~elasticflow.modeling.loading` -- the one loader: ``"default"`` resolution,
  :func:`build_policy`, :func:`load_policy`;
- :mod:`~elasticflow.modeling.time_embedding` -- the flow-time, horizon and guidance embeddings;
- :mod:`~elasticflow.modeling.language` and :mod:`~elasticflow.modeling.vision` -- the
  instruction and image encoders (:mod:`~elasticflow.modeling.local_weights`: their local
  Hugging Face folders);
- :mod:`~elasticflow.modeling.objectives` -- the training objectives and samplers: the MeanFlow
  identity by JVP, and the baselines;
- :mod:`~elasticflow.modeling.normalization` -- the statistics that travel with a policy;
- :mod:`~elasticflow.modeling.checkpoint` -- the checkpoint format (safetensors + JSON);
- :mod:`~elasticflow.modeling.inference` -- in-process inference from a checkpoint
  (:class:`ChunkPolicy`).

It may import NumPy, PyTorch, the encoders' packages, :mod:`elasticflow._core` and the
package's base modules (:mod:`elasticflow.config`, :mod:`elasticflow.checks`,
:mod:`elasticflow.outputs`, :mod:`elasticflow.shipped`), never :mod:`elasticflow.training`,
:mod:`elasticflow.deploy` or :mod:`elasticflow.benchmark`, and its own modules import each
other without a cycle (``tests/test_layout.py`` checks every import statement). Importing the
package defines both networks, which registers them with the loader.
"""

from elasticflow.modeling.base import Context, PolicyBase
from elasticflow.modeling.dit import DiTPolicy
from elasticflow.modeling.loading import LoadedPolicy, build_policy, load_policy
from elasticflow.modeling.mlp import MLPPolicy

__all__ = [
    "Context",
    "DiTPolicy",
    "LoadedPolicy",
    "MLPPolicy",
    "PolicyBase",
    "build_policy",
    "load_policy",
]
