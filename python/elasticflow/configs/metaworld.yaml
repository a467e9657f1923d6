# Meta-World MT50 policy (docs/results.md): state + instruction, 80 Hz, 4-D actions. The shipped
# default policy (models/) is exactly this config: `elasticflow train --config metaworld`
# (24,000 steps, about 22 minutes on 2 CPU cores). The recipe, one change at a time from the
# DiT recipe before it (metaworld-dit.yaml), is the ablation ladder of docs/results.md.
model:
  backbone: mlp        # residual FiLM-MLP over the flattened chunk (the DiT: metaworld-dit)
  action_dim: 4
  state_dim: 39
  num_knots: 16
  hidden: 256
  depth: 3
  mlp_ratio: 2.0
  fourier_freqs: 32
  fourier_sigma: 1.0   # sigma 4 made the JVP through FF(t) blow up (docs/results.md)
  t_min: 0.2
  t_max: 1.0
  language_encoder: minilm
objective:
  kind: meanflow
  prediction: auto     # the kind's own: x (the clean chunk; u = (z - x_hat) / t) for meanflow, imf, cfm; u for regression, diffusion
  adaptive_p: 0.0      # plain MSE in data units
  r_neq_t_fraction: 0.25
train:
  data: [data/metaworld_mt50.hdf5]
  horizon: label
  steps: 24000
  batch_size: 256
  lr: 1.0e-3
  warmup_steps: 200
  ema_decay: 0.999
  log_every: 100
  ckpt_every: 2000
  threads: 0  # every core
