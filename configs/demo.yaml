# Tiny Latent-WAM for the synthetic world, the demo and the tests: same architecture as configs/paper.yaml,
# small widths (a training step on a batch of 4 samples takes about 0.6 s on 2 CPU cores).
# The cache for this config must be built with the tiny teacher at feature size 64 (or set
# model.geometry.teacher_feature_dim to the cache's size).
name: latentwam-demo

model:
  latent_dim: 64
  num_cameras: 3
  encoder:
    backbone: vits14
    depth: 2
    embed_dim: 64
    num_heads: 2
    mlp_ratio: 2.0
    crop_hw: [224, 448]
    use_scene_queries: true
    num_scene_queries: 4
    projection_hidden_dim: 64
  geometry:
    mode: distill
    teacher_feature_dim: 64
    projector_hidden_dim: 64
    projector_depth: 2
  world_model:
    enabled: true
    frame_offsets: [-3, 0, 4, 8]
    num_layers: 2
    num_heads: 2                  # head dim 32 -> RoPE split 10|10|12 as in the paper model
    ffn_dim: 128
  ego:
    supervision: true
    decoder_hidden_dim: 64
  trajectory:
    num_layers: 2
    num_heads: 2
    ffn_dim: 128
    head_hidden_dim: 64
    pose_scale: [10.0, 10.0, 1.0]   # metres at 4 s are tens: a 300-step run reaches them (1.0: 2x worse L2@4s)
  ema:
    momentum_start: 0.99          # short runs: a faster-moving target than the paper's 0.996
    momentum_end: 1.0
    schedule: cosine

loss:
  traj_weight: 1.0
  align_weight: 0.1
  wm_weight: 0.2
  ego_weight: 0.1

data:                                 # camera names, resize, crop and filter: read from the cache's own record
  val_logs: []
  val_split: null                     # or a NAVSIM split name whose scene filter names the held-out logs
  val_scene_filter: null              # or the path of such a scene-filter YAML
  val_fraction: 0.0                   # the demo evaluates on the held-out test split's own cache
  num_workers: 1                      # 2 shared cores: one reader beside the training process
  prefetch_factor: 2
  start_method: forkserver
  pin_memory: false
  persistent_workers: true
  shared_batches: true
  shm_budget_gb: null                 # the node's ranks split it; null: half of /dev/shm

train:
  global_batch_size: 8
  micro_batch_size: 4
  epochs: 100
  max_steps: 300                      # a few minutes on 2 CPU cores
  lr: 2.0e-3                          # a tiny model and a short schedule: a higher peak than the paper's 2e-4
  min_lr: 1.0e-6
  warmup_fraction: 0.1
  weight_decay: 0.05
  grad_clip: 1.0
  precision: bf16                     # bf16 autocast only on CUDA (bf16_on_cpu: false)
  seed: 0
  device: auto
  checkpoint_every: 100
  keep_checkpoints: 2
  log_every: 1
  val_every: null
  allow_missing_supervision: false  # true: train even when a weighted loss term covers no sample
