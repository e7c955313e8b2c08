# Latent-WAM at the paper's configuration (arXiv 2603.24581, §3, §4.1, App. B-C).
# Values the paper states cite their section; "silent:" marks our choice where the paper says nothing.
# Parameters (wam-train model-summary): encoder 86.9M, trainable 104.6M, with EMA 191.5M (paper 86.6/104/191M).
name: latentwam-paper

model:
  latent_dim: 256                 # D_l (§4.1)
  num_cameras: 3                  # the cache's views, in its order: CAM_L0, CAM_F0, CAM_R0 (§4.1)
  encoder:
    backbone: vitb14              # DINOv2-Base, D_e 768, 86.6M (§4.1); Table 5 ablation: vits14
    pretrained_weights: null      # path to dinov2_vitb14_pretrain.pth or facebook/dinov2-base model.safetensors
    depth: null                   # the variant's own (12)
    embed_dim: null               # the variant's own (768)
    num_heads: null               # the variant's own (12)
    mlp_ratio: null               # the variant's own (4)
    crop_hw: [224, 448]           # (H, W) App. B.1, must equal the cache's crop; pos-embed interpolated to 16x32
    use_scene_queries: true             # scene queries (Table 3)
    num_scene_queries: 16         # N per camera (§4.1)
    projection_hidden_dim: 256    # silent: D_e -> D_l MLP as LLaVA-1.5's 2-layer GELU projector (hidden = D_l)
    shared_projection: true       # §3.2 "an MLP" projects both query and patch outputs
    lora_rank: 0                  # full fine-tuning (Table 5: LoRA hurts); >0 enables the LoRA ablation
    lora_alpha: 16.0              # silent (LoRA ablation only): PEFT's default scale numerator
    lora_targets: [qkv, proj]     # silent (LoRA ablation only): attention projections, as in the LoRA paper
  geometry:
    mode: distill                 # §3.2 distillation (Table 4: concat / off are the ablations)
    teacher_feature_dim: 2048     # D_g of WorldMirror (App. B.4); must equal the cache's
    projector_hidden_dim: 2048    # silent: phi shaped like REPA's alignment projector (hidden 2048)
    projector_depth: 3            # silent: REPA's 3 linear layers with SiLU
  world_model:
    enabled: true                 # Table 3
    frame_offsets: [-3, 0, 4, 8]  # T = 4, stride 4 (Table 6); must equal the cache's
    num_layers: 4                 # §4.1
    num_heads: 8                  # §4.1
    ffn_dim: 1024                 # §4.1
    dropout: 0.0                  # silent: none
    norm_first: true              # silent ("standard Transformer decoder"): pre-norm
    rope_bases: [50.0, 10.0, 100.0]   # §3.3: time, camera, token
    rope_dims: null               # silent: head dim 32 split t|m|n = 10|10|12 (even parts, none unrotated)
    query_time_index: target      # silent: a future query carries the time index of the frame it predicts
  ego:
    status_dim: 8                 # command one-hot 4 + velocity 2 + acceleration 2 (§3.3)
    num_commands: 4               # left, forward, right, unknown
    activation: gelu              # silent ("single-layer MLP"): GELU
    supervision: true             # Table 3 "Ego Status"
    decoder_hidden_dim: 256       # silent: each ego decoder is a 2-layer MLP with hidden D_l
  trajectory:
    num_candidates: 4             # K, one per command (§3.4)
    num_poses: 8                  # n_p, 0.5 s to 4 s
    num_layers: 4                 # §4.1
    num_heads: 8                  # §4.1
    ffn_dim: 1024                 # §4.1
    dropout: 0.0                  # silent: none
    norm_first: true              # silent: pre-norm
    head_hidden_dim: 256          # silent ("a lightweight MLP"): 2 layers, hidden D_l
    pose_scale: [1.0, 1.0, 1.0]   # silent: raw metres / radians (a 100-epoch schedule reaches them)
  ema:
    momentum_start: 0.996         # silent on values: BYOL / I-JEPA start
    momentum_end: 1.0             # reached at the last step
    schedule: cosine              # silent: BYOL cosine ramp

loss:
  traj_weight: 1.0                # §3.5
  align_weight: 0.1               # alpha (§3.5)
  wm_weight: 0.2                  # beta (§3.5)
  ego_weight: 0.1                 # gamma (§3.5)
  ego_command_weight: 1.0         # L_ego = L_cmd + L_v + L_a (§3.5)
  ego_velocity_weight: 1.0
  ego_acceleration_weight: 1.0
  wm_target_layernorm: false      # silent: plain MSE to the EMA world status, as written

data:                                 # camera names, resize, crop and filter: read from the cache's own record
  val_logs: []                        # e.g. NAVSIM's val_logs (214 of navtrain's 1,192 logs) to hold out
  val_split: null                     # or a NAVSIM split whose scene filter's log_names are held out
  val_scene_filter: null              # or a scene-filter YAML path (at most one of val_* may be set)
  val_fraction: 0.0                   # silent: the paper trains on all of navtrain and tests on navtest
  num_workers: 8                      # per rank (4-8 per GPU is the usual range for image-heavy loaders)
  prefetch_factor: 2                  # micro-batches in flight per worker
  start_method: forkserver            # never fork with zarr's I/O thread (a forked child can deadlock)
  pin_memory: true
  persistent_workers: true
  shared_batches: true                # workers fill preallocated /dev/shm slots: 8 x 3 x 16 x 28.8 MB = 11.1 GB per rank
  shm_budget_gb: null                 # the node's ranks split it; null: half of /dev/shm (fewer slots, or none, when short)

train:
  global_batch_size: 512              # §4.1
  micro_batch_size: 16                # §4.1: 512 over 32 A100s; fewer GPUs accumulate (512 / (ranks x 16))
  epochs: 100                         # §4.1
  max_steps: null                     # set to stop earlier; the schedules then span max_steps
  lr: 2.0e-4                          # §4.1 AdamW
  min_lr: 1.0e-6                      # §4.1 cosine end
  warmup_fraction: 0.1                # §4.1 linear warm-up over the first 10% of steps
  weight_decay: 0.05                  # §4.1
  betas: [0.9, 0.999]                 # silent: PyTorch defaults
  decay_norms_and_biases: false       # silent: no decay on biases, norms, tokens, queries (DINOv2 practice)
  grad_clip: 1.0                      # silent: global-norm clipping at 1.0 (DINOv2 / ViT recipes)
  precision: bf16                     # §4.1 BF16 mixed precision (autocast on CUDA)
  bf16_on_cpu: false
  seed: 0
  device: auto
  checkpoint_every: 1000              # optimiser steps (100 epochs of navtrain = 20,100 steps)
  keep_checkpoints: 3
  log_every: 10
  val_every: 2000                     # only when data.val_logs / val_fraction hold logs out
  val_batches: null
  find_unused_parameters: false
  init_from: null                     # or a checkpoint to start from (fine-tuning; its model config must be this one)
  allow_missing_supervision: false  # true: train even when a weighted loss term covers no sample
  trace_samples: false
