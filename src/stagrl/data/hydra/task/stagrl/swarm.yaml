# BenchMARL task stagrl/swarm (stagrl.experiments.benchmarl.TaskConfig checks it)
defaults:
  - stagrl_swarm_config
  - _self_

preset: paper-n30-l0.6   # a scenario preset of stagrl/data/presets.toml
num_agents: null         # overrides of the preset (null: the preset's)
arrival_rate: null
horizon: null
max_obs_tasks: 16        # K observed-task slots per agent
max_global_tasks: 128    # A global task slots in the critic's state
