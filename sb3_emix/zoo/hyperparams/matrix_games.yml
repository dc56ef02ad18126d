# One-step cooperative matrix games: both agents receive the payoff, so "mean" makes the team reward
# the payoff itself. An env step is an episode: epsilon anneals over episodes' worth of steps.

climbing:
  env: sb3_emix.envs:climbing_game
  env_kwargs: {n_steps: 1}
  team_kwargs: {reward_aggregation: mean}
  model_kwargs: {exploration_steps: 2000, target_update_interval: 50}
  timesteps: 5000
  description: >-
    Climbing matrix game (Claus & Boutilier, 1998), one step: the optimum 11 lies next to -30
    penalties, so the team must coordinate on it. Monotonic mixers often settle on 7 or 5.

penalty:
  env: sb3_emix.envs:penalty_game
  env_kwargs: {k: -100.0, n_steps: 1}
  team_kwargs: {reward_aggregation: mean}
  model_kwargs: {exploration_steps: 2000, target_update_interval: 50}
  timesteps: 5000
  description: >-
    Penalty matrix game, k=-100, one step: two optima (10) that cost k when the agents miscoordinate.
