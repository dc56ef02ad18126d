# Multi-Robot Warehouse (rware, the envs extra): robots carry requested shelves to the goal and back.

rware-tiny-2ag:
  env: sb3_emix.envs:RwareParallelEnv
  env_kwargs: {env_id: rware-tiny-2ag-v2}
  team_kwargs: {}
  # A delivery is many steps away: explore for longer.
  model_kwargs:
    exploration_steps: 200000
    policy_kwargs: {optimizer_class: "torch.optim.adam:Adam"}
  timesteps: 2000000
  description: >-
    Multi-Robot Warehouse tiny, 2 agents: deliver requested shelves to the goal and return them;
    500-step episodes, sparse delivery rewards (summed). Adam at lr 5e-4, epsilon over 200k steps; untuned.
