# Level-Based Foraging (lbforaging, the envs extra): agents of a level load food of at most the sum
# of their levels; "coop" foods need every agent. Food is rare under random play, so epsilon
# anneals over half the budget; Adam at lr 5e-4 (the settings compared in docs/results.md).

lbf-8x8-2p-2f-coop:
  env: sb3_emix.envs:LBFParallelEnv
  env_kwargs: {env_id: Foraging-8x8-2p-2f-coop-v3}
  team_kwargs: {}
  model_kwargs:
    learning_rate: 0.0005
    exploration_steps: 250000
    policy_kwargs: {optimizer_class: "torch.optim.adam:Adam"}
  timesteps: 500000
  description: >-
    Level-Based Foraging 8x8, 2 players, 2 foods, cooperative: both players must load each food
    together; sparse reward, at most 1.0 per episode. Adam, lr 5e-4, epsilon over 250k steps.

lbf-5x5-2p-1f-coop:
  env: sb3_emix.envs:LBFParallelEnv
  env_kwargs: {env_id: Foraging-5x5-2p-1f-coop-v3}
  team_kwargs: {}
  model_kwargs:
    learning_rate: 0.0005
    exploration_steps: 50000
    policy_kwargs: {optimizer_class: "torch.optim.adam:Adam"}
  timesteps: 100000
  description: >-
    Level-Based Foraging 5x5, 2 players, 1 food, cooperative: both players must load it together;
    sparse reward, at most 1.0 per episode. Adam, lr 5e-4, epsilon over 50k steps; untuned.
