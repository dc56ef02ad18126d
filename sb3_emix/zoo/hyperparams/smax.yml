# SMAX (JaxMARL's StarCraft-like env in JAX; the smax extra) against its heuristic enemies: win the
# battle. The team reward is SMAX's; the greedy win rate is reported. EMIX's defaults (the paper's
# hyperparameters), fed the anchors' data: JaxMARL's QMIX samples 16 real transitions per env step
# collected, and rounds of 64 collected episodes, each followed by 36 gradient steps of 32 episodes,
# sample about 18 whatever the episode length (chosen by a probe over bigger batches,
# benchmarks/results/smax_cadence/PLAN.md). Epsilon over 100k steps is about 3,900 gradient steps
# on 3m, JaxMARL's count. The first seven maps are the paper's Table 1 maps that SMAX has.

smax-3m:
  env: sb3_emix.envs:smax
  env_kwargs: {map_name: 3m, n_envs: 16}
  team_kwargs: {}
  model_kwargs: &smax_cadence {train_freq: [64, episode], gradient_steps: 36, batch_size: 32, exploration_steps: 100000}
  timesteps: 1000000
  description: >-
    SMAX 3m: 3 Marines against 3 Marines; 16 copies, the paper's hyperparameters fed about 18 real
    sampled transitions per env step. Needs the smax extra.

smax-8m:
  env: sb3_emix.envs:smax
  env_kwargs: {map_name: 8m, n_envs: 16}
  team_kwargs: {}
  model_kwargs: *smax_cadence
  timesteps: 1000000
  description: >-
    SMAX 8m: 8 Marines against 8 Marines; 16 copies, the paper's hyperparameters fed about 18 real
    sampled transitions per env step. Needs the smax extra.

smax-2s3z:
  env: sb3_emix.envs:smax
  env_kwargs: {map_name: 2s3z, n_envs: 16}
  team_kwargs: {}
  model_kwargs: *smax_cadence
  timesteps: 1000000
  description: >-
    SMAX 2s3z: 2 Stalkers and 3 Zealots against the same; 16 copies, the paper's hyperparameters fed
    about 18 real sampled transitions per env step. Needs the smax extra.

smax-3s5z:
  env: sb3_emix.envs:smax
  env_kwargs: {map_name: 3s5z, n_envs: 16}
  team_kwargs: {}
  model_kwargs: *smax_cadence
  timesteps: 1000000
  description: >-
    SMAX 3s5z: 3 Stalkers and 5 Zealots against the same; 16 copies, the paper's hyperparameters fed
    about 18 real sampled transitions per env step. Needs the smax extra.

smax-3s_vs_5z:
  env: sb3_emix.envs:smax
  env_kwargs: {map_name: 3s_vs_5z, n_envs: 16}
  team_kwargs: {}
  model_kwargs: *smax_cadence
  timesteps: 1000000
  description: >-
    SMAX 3s_vs_5z: 3 Stalkers against 5 Zealots; 16 copies, the paper's hyperparameters fed about 18
    real sampled transitions per env step. Needs the smax extra.

smax-5m_vs_6m:
  env: sb3_emix.envs:smax
  env_kwargs: {map_name: 5m_vs_6m, n_envs: 16}
  team_kwargs: {}
  model_kwargs: *smax_cadence
  timesteps: 1000000
  description: >-
    SMAX 5m_vs_6m: 5 Marines against 6, outnumbered; 16 copies, the paper's hyperparameters fed
    about 18 real sampled transitions per env step. Needs the smax extra.

smax-10m_vs_11m:
  env: sb3_emix.envs:smax
  env_kwargs: {map_name: 10m_vs_11m, n_envs: 16}
  team_kwargs: {}
  model_kwargs: *smax_cadence
  timesteps: 1000000
  description: >-
    SMAX 10m_vs_11m: 10 Marines against 11, outnumbered; 16 copies, the paper's hyperparameters fed
    about 18 real sampled transitions per env step. Needs the smax extra.

smax-smacv2_5_units:
  env: sb3_emix.envs:smax
  env_kwargs: {map_name: smacv2_5_units, n_envs: 16}
  team_kwargs: {}
  model_kwargs: *smax_cadence
  timesteps: 1000000
  description: >-
    SMAX smacv2_5_units: SMACv2-style, 5 units against 5 whose unit types and start positions
    (surrounded or reflected) are drawn anew every episode; 16 copies, the paper's hyperparameters
    fed about 18 real sampled transitions per env step. Needs the smax extra.

smax-smacv2_10_units:
  env: sb3_emix.envs:smax
  env_kwargs: {map_name: smacv2_10_units, n_envs: 16}
  team_kwargs: {}
  model_kwargs: *smax_cadence
  timesteps: 1000000
  description: >-
    SMAX smacv2_10_units: SMACv2-style, 10 units against 10 whose unit types and start positions
    (surrounded or reflected) are drawn anew every episode; 16 copies, the paper's hyperparameters
    fed about 18 real sampled transitions per env step. Needs the smax extra.
