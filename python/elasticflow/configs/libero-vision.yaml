# LIBERO camera policy (docs/libero.md): both cameras of the official datasets (agentview and the
# wrist's eye-in-hand, 64 x 64) + the community's 8-D proprioception (ee_pos, ee_ori,
# gripper_states; no object poses) + the instruction, 20 Hz, 7-D OSC_POSE actions. The MT10
# camera recipe (metaworld-vision.yaml) with LIBERO's sizes; each view goes through the same
# keypoint CNN and their tokens are averaged into the context:
#   elasticflow data libero --tasks libero_object --episodes-per-task 20 --images \
#       --image-size 64 --out data/libero/libero_object_img64
#   elasticflow train --config libero-vision train.out_dir=runs/libero/object-vision
model:
  backbone: mlp
  action_dim: 7
  state_dim: 8
  num_knots: 16
  hidden: 256
  depth: 3
  mlp_ratio: 2.0
  fourier_freqs: 32
  fourier_sigma: 1.0
  t_min: 0.2
  t_max: 1.0
  language_encoder: minilm
  vision_encoder: keypoints
  image_dim: 128
objective:
  kind: meanflow
  prediction: auto     # the kind's own: x (the clean chunk; u = (z - x_hat) / t) for meanflow, imf, cfm; u for regression, diffusion
  adaptive_p: 0.0
  r_neq_t_fraction: 0.25
train:
  data: [data/libero/libero_object_img64]
  state_keys: [ee_pos, ee_ori, gripper_states]
  image_keys: [agentview_rgb, eye_in_hand_rgb]
  horizon: label
  steps: 8000
  batch_size: 128
  lr: 1.0e-3
  warmup_steps: 200
  ema_decay: 0.999
  log_every: 100
  ckpt_every: 1000
  threads: 0
