# The `explorer` preset: the paper's MDP (same scene, LIDAR, actions, C_step, T as default.yaml) with an
# observation that remembers where the map is complete -- egocentric top-down grids of the onboard map
# and the flown path (mission/perception/explorer.py) -- and a novelty term added to Eq. 6-8 (β per
# voxel occupied for the first time) -- and the move shield (mission/perception/shield.py): the Q-network picks among
# the moves the onboard map shows safe and that do not undo the last step. A policy trained here flies with
# `--config configs/explorer.yaml`.
# Double/dueling DQN, 3-step returns, prioritised replay, as the `strong` preset.
base: default.yaml

explorer:
  enabled: true
  novelty_reward: 0.001
  shield: true

train:
  preset: explorer
  total_steps: 60000
  learning_rate: 0.00025
  batch_size: 64
  buffer_size: 30000
  gamma: 0.97
  train_every_episodes: 0
  train_every_steps: 4
  gradient_steps: 1
  target_update_every_steps: 500
  learning_starts: 2000
  epsilon_start: 1.0
  epsilon_end: 0.03
  epsilon_decay_steps: 25000
  double_dqn: true
  dueling: true
  n_step: 3
  prioritized: true
  checkpoint_every_steps: 5000
