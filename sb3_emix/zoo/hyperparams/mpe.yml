# MPE (mpe2): particle-world tasks with a shared reward, 25-step episodes, discrete actions.
# model_kwargs {} is EMIX's defaults: the paper's hyperparameters.

simple_spread:
  env: sb3_emix.envs:simple_spread
  # local_ratio 0: every agent receives the shared (global) reward, a cooperative task.
  env_kwargs: {N: 3, local_ratio: 0.0, max_cycles: 25, continuous_actions: false}
  team_kwargs: {}
  model_kwargs: {}
  timesteps: 100000
  description: >-
    MPE simple_spread: 3 agents must cover 3 landmarks without colliding; 25-step episodes, shared
    reward summed over the agents. The paper's hyperparameters; 100k steps show learning, not convergence.

# mpe2's other cooperative tasks: every agent receives the same reward, so "mean" makes the team
# reward that reward.
simple_reference:
  env: sb3_emix.envs:mpe2_env
  env_kwargs: {task: simple_reference, local_ratio: 0.0, max_cycles: 25, continuous_actions: false}
  team_kwargs: {reward_aggregation: mean}
  model_kwargs: {}
  timesteps: 100000
  description: >-
    MPE simple_reference: 2 agents, each knows the other's goal landmark and must tell it (10 words)
    while moving to its own; 25-step episodes, shared reward. The paper's hyperparameters; untuned.

simple_speaker_listener:
  env: sb3_emix.envs:simple_speaker_listener
  env_kwargs: {max_cycles: 25, continuous_actions: false}
  team_kwargs: {reward_aggregation: mean}
  model_kwargs: {}
  timesteps: 100000
  description: >-
    MPE simple_speaker_listener: a speaker that sees the goal's colour and a listener that must reach
    it (spaces padded to one); 25-step episodes, shared reward. The paper's hyperparameters; untuned.

simple_formation:
  env: sb3_emix.envs:mpe2_env
  env_kwargs: {task: simple_formation, N: 4, max_cycles: 25, continuous_actions: false}
  team_kwargs: {reward_aggregation: mean}
  model_kwargs: {}
  timesteps: 100000
  description: >-
    MPE simple_formation: 4 agents must stand on a circle of radius 0.5 around a landmark; 25-step
    episodes, shared reward. The paper's hyperparameters; untuned.

simple_line:
  env: sb3_emix.envs:mpe2_env
  env_kwargs: {task: simple_line, N: 4, max_cycles: 25, continuous_actions: false}
  team_kwargs: {reward_aggregation: mean}
  model_kwargs: {}
  timesteps: 100000
  description: >-
    MPE simple_line: 4 agents must spread evenly along a line between two landmarks; 25-step
    episodes, shared reward. The paper's hyperparameters; untuned.
