# Meta-World MT10 policy from pixels (docs/vision.md): one 64x64 camera (corner3, the fast render
# settings of DESIGN.md section 8) + proprioception (hand position and gripper, now and one step
# earlier; no object or goal coordinates) + the instruction, 80 Hz, 4-D actions. The shipped
# model elasticflow-mt10-vision (models/) is exactly this config:
#   elasticflow data metaworld --tasks mt10 --episodes-per-task 50 --seed 0 --images \
#       --out data/metaworld_mt10_images.hdf5
#   elasticflow train --config metaworld-vision
model:
  backbone: mlp        # residual FiLM-MLP; the image token is part of its context vector
  action_dim: 4
  state_dim: 8         # obs/proprio (benchmark.metaworld.PROPRIO_INDEX)
  num_knots: 16
  hidden: 256
  depth: 3
  mlp_ratio: 2.0
  fourier_freqs: 32
  fourier_sigma: 1.0
  t_min: 0.2
  t_max: 1.0
  language_encoder: minilm
  vision_encoder: keypoints   # GroupNorm CNN + spatial softmax, random shift of 4 px
  image_dim: 128
objective:
  kind: meanflow
  prediction: auto     # the kind's own: x (the clean chunk; u = (z - x_hat) / t) for meanflow, imf, cfm; u for regression, diffusion
  adaptive_p: 0.0
  r_neq_t_fraction: 0.25
train:
  data: [data/metaworld_mt10_images.hdf5]
  state_keys: [proprio]
  image_keys: [corner3_image]
  horizon: label
  steps: 20000
  batch_size: 128
  lr: 1.0e-3
  warmup_steps: 200
  ema_decay: 0.999
  log_every: 100
  ckpt_every: 2000
  threads: 0  # every core
