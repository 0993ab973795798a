preset: pretrain
model:
  preset: tiny-cnn
  head: deterministic
  num_samples: 25
  mano: null
  init_checkpoint: /work/pretrain_runs/shipped/checkpoints/step-008000.ckpt
  freeze_backbone: false
data:
  train:
  - kind: rendered
    root: ''
    split: training
    weight: 1.0
    subset: null
    hands: 2097152
    image_px: 128
    scene: front
  val:
  - kind: rendered
    root: ''
    split: evaluation
    weight: 1.0
    subset: null
    hands: 500
    image_px: 128
    scene: front
  batch_size: 32
  val_batch_size: 50
  num_workers: 2
  max_val_samples: null
  augment: true
optim:
  lr: 0.0005
  weight_decay: 0.0001
  betas:
  - 0.9
  - 0.999
  grad_clip: 0.0
  schedule: cosine
  warmup_steps: 0
  min_lr_ratio: 0.02
loss:
  keypoints_3d: 0.05
  keypoints_2d: 0.01
  global_orient: 0.01
  hand_pose: 0.01
  betas: 0.0005
  adversarial: 0.0
  lambda_nll: 0.0005
  lambda_mse: 0.0005
  mse: mc
  nll: paper
trainer:
  max_steps: 12000
  val_every_steps: 1000
  checkpoint_every_steps: 500
  log_every_steps: 50
  accelerator: auto
  devices: 1
  num_nodes: 1
  strategy: auto
  precision: auto
  seed: 1
  deterministic: false
  progress_bar: false
