"""The policy model: what a trained ElasticFlow policy is, independent of how it was trained or
where it runs.

It owns the networks (:mod:`~elasticflow.modeling.dit`, the DiT; :mod:`~elasticflow.modeling.mlp`,
the FiLM-MLP; their shared :mod:`~elasticflow.modeling.base` and the
:mod:`~elasticflow.modeling.factory` that builds one from a config), the flow-time, horizon and
guidance embeddings (:mod:`~elasticflow.modeling.time_embedding`), the language and vision
encoders (:mod:`~elasticflow.modeling.encoders`), the training objectives and samplers -- the
MeanFlow identity by JVP and the baselines (:mod:`~elasticflow.modeling.objectives`) -- the
normalisation statistics that travel with a policy (:mod:`~elasticflow.modeling.normalization`),
the checkpoint format (:mod:`~elasticflow.modeling.checkpoint`: safetensors + JSON) and
in-process inference from a checkpoint (:mod:`~elasticflow.modeling.inference`). It may import
NumPy, PyTorch, the encoders' packages, :mod:`elasticflow._core`, :mod:`elasticflow.config` and
:mod:`elasticflow.user_input`, never :mod:`elasticflow.training`, :mod:`elasticflow.deploy` or
:mod:`elasticflow.benchmark` (``tests/test_layout.py`` checks every import statement).
"""
