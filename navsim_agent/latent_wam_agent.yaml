# Latent-WAM as a NAVSIM agent: copy this file into a navsim checkout's agent config group,
#   $NAVSIM_DEVKIT_ROOT/navsim/planning/script/config/common/agent/latent_wam_agent.yaml
# and run navsim's scripts with `agent=latent_wam_agent agent.checkpoint_path=/path/to/run` (docs/navsim_eval.md).
# The latent-wam package must be installed in navsim's Python environment (pip install -e <this repo>).
_target_: navsim_agent.agent.LatentWAMAgent
_convert_: 'all'

trajectory_sampling:
  _target_: nuplan.planning.simulation.trajectory.trajectory_sampling.TrajectorySampling
  _convert_: 'all'
  time_horizon: 4
  interval_length: 0.5

checkpoint_path: ???          # a step-*.pt of wam-train run, or its run directory (the latest checkpoint)
device: auto                  # cuda when available, else cpu; or cuda:N
bf16_on_cuda: true            # plan under bfloat16 autocast on CUDA (float32 on CPU)
num_history_frames: 4         # the scene filter's num_history_frames (navtest, navhard: 4)
