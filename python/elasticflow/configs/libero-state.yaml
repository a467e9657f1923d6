# LIBERO state policy (docs/libero.md): proprioception + the pose of every object and articulated
# fixture of the suite (benchmark.libero: object_slots) + the instruction, 20 Hz, 7-D OSC_POSE
# actions. The MT50 recipe (metaworld.yaml) with LIBERO's sizes; state_dim is that of
# libero_object (15 + 11 x 11 slots): other suites override it (libero_spatial and libero_goal
# 92, libero_10 290, libero_90 400), and train.data names their folder:
#   elasticflow data libero --tasks libero_object --episodes-per-task 50 --out data/libero/libero_object
#   elasticflow train --config libero-state train.out_dir=runs/libero/object-state
model:
  backbone: mlp
  action_dim: 7
  state_dim: 136
  num_knots: 16
  hidden: 256
  depth: 3
  mlp_ratio: 2.0
  fourier_freqs: 32
  fourier_sigma: 1.0
  t_min: 0.2           # 4 to 20 control steps at 20 Hz
  t_max: 1.0
  language_encoder: minilm
objective:
  kind: meanflow
  prediction: auto     # the kind's own: x (the clean chunk; u = (z - x_hat) / t) for meanflow, imf, cfm; u for regression, diffusion
  adaptive_p: 0.0
  r_neq_t_fraction: 0.25
train:
  data: [data/libero/libero_object]
  state_keys: [ee_pos, ee_ori, gripper_states, joint_states, object_slots]
  horizon: label
  steps: 12000
  batch_size: 256
  lr: 1.0e-3
  warmup_steps: 200
  ema_decay: 0.999
  log_every: 100
  ckpt_every: 2000
  threads: 0
