# The Meta-World MT50 recipe before issue 10 (the DiT; docs/results.md, "ablation ladder"): the
# base that experiments/recipe_ablations.py changes one setting at a time. State + instruction, 80 Hz.
# Until issue 10 the shipped default policy was this config trained with the meanflow objective
# (6,000 steps); its baselines used objective.kind=regression|cfm|diffusion.
model:
  backbone: dit
  mlp_ratio: 4.0
  fourier_sigma: 4.0
  action_dim: 4
  state_dim: 39
  num_knots: 16
  hidden: 96
  depth: 3
  heads: 4
  fourier_freqs: 32
  t_min: 0.2
  t_max: 1.0
  language_encoder: minilm
objective:
  kind: meanflow
  prediction: u        # the network is the average velocity itself
  adaptive_p: 1.0      # adaptive loss weight 1 / (err + eps)
  r_neq_t_fraction: 0.5
  guidance_scale: 2.0
train:
  data: [data/metaworld_mt50.hdf5]
  horizon: label
  steps: 4000
  batch_size: 128
  lr: 1.0e-3
  warmup_steps: 200
  ema_decay: 0.999
  log_every: 100
  ckpt_every: 1000
  threads: 0  # every core
