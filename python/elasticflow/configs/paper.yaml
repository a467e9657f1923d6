# The method paper's scale: a ~150M-parameter DiT (train on GPUs: torchrun --nproc_per_node N).
# The paper conditions on SigLIP image tokens and T5 language tokens; point the encoders at
# local checkpoints, e.g. vision_encoder: siglip:/models/siglip-base, language_encoder: t5:/models/t5-base.
model:
  backbone: dit
  mlp_ratio: 4.0
  fourier_freqs: 64
  fourier_sigma: 4.0
  num_knots: 16
  hidden: 768
  depth: 10
  heads: 12
  # the state also enters the AdaLN conditioning vector: +8.8 points on MT50 for the DiT recipe
  # (docs/results.md, row dit-state); metaworld-dit.yaml keeps it off as the ladder's base row
  state_to_cond: true
  language_encoder: minilm
objective:
  kind: meanflow
  prediction: u        # the network is the average velocity itself
  adaptive_p: 1.0      # adaptive loss weight 1 / (err + eps)
  r_neq_t_fraction: 0.5
  guidance_scale: 2.0
train:
  steps: 200000
  batch_size: 256
  lr: 1.0e-4
  warmup_steps: 2000
  ema_decay: 0.9999
  log_every: 100
  ckpt_every: 5000
