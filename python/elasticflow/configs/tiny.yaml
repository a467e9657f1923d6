# A tiny CPU model for tests and smoke runs (< 100k parameters, dependency-free text encoder).
model:
  backbone: dit
  mlp_ratio: 4.0
  fourier_sigma: 4.0
  num_knots: 8
  hidden: 32
  depth: 2
  heads: 2
  fourier_freqs: 16
  language_encoder: hash:32
objective:
  kind: meanflow
  prediction: u        # the network is the average velocity itself
  adaptive_p: 1.0      # adaptive loss weight 1 / (err + eps)
  r_neq_t_fraction: 0.5
  guidance_scale: 2.0
train:
  steps: 30
  batch_size: 16
  lr: 1.0e-3
  warmup_steps: 5
  log_every: 5
  ckpt_every: 100      # 200 steps leave ckpt_0000100, ckpt_0000200 and last/
  ema_decay: 0.9
  threads: 1
