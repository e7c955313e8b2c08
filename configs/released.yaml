# Latent-WAM as the public Latent-WAM release trains it (model.variant: released): its architecture (the one
# its model.safetensors fits; `wam-train import-released` / `export-released`) and its training recipe.
# Every value is the release's; "paper:" says what configs/paper.yaml uses where that differs. The paper
# variant's own options (projector shapes, pre-norm, LoRA, paper RoPE, ...) do not apply and are left out.
# Parameters (wam-train model-summary): 100,494,860 as the release's file counts them (its four world-model
# layers are one shared layer, stored four times), 97,334,540 counted once; plus the EMA copy of the encoder.
name: latentwam-released

model:
  variant: released               # the release's architecture (paper: paper)
  latent_dim: 256                 # the release's model_dim (as paper)
  num_cameras: 3                  # the release's three views: CAM_L0, CAM_F0, CAM_R0 (as paper)
  encoder:
    backbone: vitb14              # the release's facebook/dinov2-base, 768-d (as paper)
    pretrained_weights: null      # the released weights replace it (import-released); a path to train from DINOv2
    depth: null                   # the variant's own (12), as the release's dinov2-base
    embed_dim: null               # the variant's own (768)
    num_heads: null               # the variant's own (12)
    mlp_ratio: null               # the variant's own (4)
    crop_hw: [224, 448]           # the release's crop_height x crop_width (as paper)
    num_scene_queries: 16         # the release's scene_tokens_per_view (as paper)
  geometry:
    mode: distill                 # the release always aligns to the teacher (as paper)
    teacher_feature_dim: 2048     # the release's WorldMirror feature_dim (as paper)
  world_model:
    frame_offsets: [-3, 0, 4, 8]  # the release's time_offsets_s -1.5, 0, 2, 4 s (as paper)
    num_layers: 4                 # the release's 4 layers, one shared layer applied 4 times (paper: 4 distinct)
    num_heads: 8                  # the release's (as paper)
    ffn_dim: 1024                 # the release's feedforward_dim (as paper)
    dropout: 0.0                  # the release's (as paper)
  ego:
    status_dim: 8                 # the release's command one-hot 4 + velocity 2 + acceleration 2 (as paper)
    num_commands: 4               # the release's four driving commands (as paper)
  trajectory:
    num_candidates: 4             # the release's num_modes, one per command (as paper)
    num_poses: 8                  # the release's time_horizon 4 s / interval 0.5 s (as paper)
    num_layers: 4                 # the release's 4 independent post-norm layers (paper: 4, pre-norm)
    num_heads: 8                  # the release's (as paper)
    ffn_dim: 1024                 # the release's (as paper)
    dropout: 0.0                  # the release's (as paper)
  ema:
    momentum_start: 0.999         # the release's target_momentum (paper: 0.996)
    momentum_end: 0.999           # the release's momentum never changes (paper: 1.0)
    schedule: constant            # the release's (paper: cosine)
  released:                       # the release's own architecture values (the paper variant has none of them)
    projector_hidden_dim: 1024    # the release's dino_projector hidden width (paper: a 256-wide projector)
    geometry_hidden_dim: 1024     # the release's geometry_projector hidden width (paper: 2048, 3 layers)
    head_hidden_dim: 1024         # the release's trajectory-head and mode-encoder MLPs (paper: 256)
    ego_head_hidden_dim: 1024     # the release's ego decoders (paper: 256)
    rope_bases: [10.0, 10.0, 100.0]   # the release's (time, view, token) bases (paper: 50, 10, 100)
    rope_dims: [8, 8, 16]         # the release's head-dim split (paper: 10, 10, 12)
    key_time_indices: [1, 4, 8]   # the release's RoPE times of the observed frames (paper: 0, 1, 2)
    query_time_indices: [4, 8, 12]    # the release's RoPE times of the predicted frames (paper: 1, 2, 3)
    attention_mask: block_diagonal    # the release's: block i sees frame i only (paper: block-causal)
    image_transform: none             # the crop as the release's processor cuts a raw frame: build the cache with
                                      # --resize-filter pil_bicubic (hf_processor: the processor on a crop, zoomed)

loss:
  traj_weight: 1.0                # the release's trajectory weight (as paper)
  align_weight: 0.1               # the release's geometry weight (as paper)
  wm_weight: 0.2                  # the release's world_model weight (as paper)
  ego_weight: 0.2                 # the release's ego_status weight (paper: 0.1)
  ego_command_weight: 1.0         # the release's L_ego = CE + MSE(v) + MSE(a) (as paper)
  ego_velocity_weight: 1.0        # the release's (as paper)
  ego_acceleration_weight: 1.0    # the release's (as paper)
  wm_target_layernorm: false      # the release's plain MSE to the EMA target (as paper)
  traj_mode_selection: winner_take_all   # the release's WTA by final-pose L1 (paper: command)
  traj_wrap_heading: false        # the release's plain heading difference (paper: true)
  align_cosine_axis: time         # the release's cosine across the T frames (paper: feature)

data:                                 # the release trains on navtrain; ours reads the cache's own record
  val_logs: []                        # the release holds out no logs (as paper)
  val_split: null
  val_scene_filter: null
  val_fraction: 0.0                   # the release's (as paper)
  num_workers: 8                      # ours, as paper (the release's loader is not ours)
  prefetch_factor: 2                  # ours, as paper
  start_method: forkserver            # ours, as paper
  pin_memory: true                    # ours, as paper
  persistent_workers: true            # ours, as paper
  shared_batches: true                # ours, as paper
  shm_budget_gb: null                 # ours, as paper

train:
  global_batch_size: 512              # the release's 8 nodes x 8 GPUs x 8 (as paper)
  micro_batch_size: 16                # ours, as paper (the release: 8 per GPU on 64 GPUs)
  epochs: 100                         # the release's (as paper)
  max_steps: null
  lr: 2.0e-4                          # the release's learning_rate (as paper)
  min_lr: 1.0e-6                      # the release's cosine eta_min (as paper)
  warmup_fraction: 0.1                # the release's 10% warm-up (as paper)
  lr_schedule: release                # the release's warm-up from 0.01 x lr, per step (paper: paper)
  weight_decay: 0.0                   # the release's Adam without decay: AdamW at 0 is the same update (paper: 0.05)
  betas: [0.9, 0.999]                 # the release's Adam defaults (as paper)
  decay_norms_and_biases: false       # nothing decays at weight_decay 0 (as paper)
  grad_clip: 45.0                     # the release's gradient-norm clip (paper: 1.0)
  precision: bf16                     # the release's bf16-mixed (as paper)
  bf16_on_cpu: false
  seed: 0
  device: auto
  checkpoint_every: 1000              # ours, as paper (the release saves every 5 epochs)
  keep_checkpoints: 3
  log_every: 10
  val_every: 2000
  val_batches: null
  find_unused_parameters: true        # the release's DDP setting: its mode-logit MLP gets no gradient (paper: false)
  init_from: null                     # e.g. runs/released (import-released) to fine-tune the release's weights
  allow_missing_supervision: false
  trace_samples: false
