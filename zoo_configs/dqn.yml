# rl-zoo hyperparameters for SB3's DQN on sb3-csrl's environments, to compare with CSRL on the
# same observations (MultiDiscrete feature vectors, one-hot encoded by SB3's MlpPolicy).
#   python -m sb3_csrl.zoo train --algo dqn --env CSRL/PickupPlace-v0 -tb logs/tb
#
# How these were chosen (rl_zoo3 2.9.2's own optimizer, nothing hand-picked after the fact):
#   python -m sb3_csrl.zoo train --algo dqn --env ENV -optimize --n-trials 8 --n-timesteps 50000 \
#       --sampler tpe --pruner median --n-evaluations 2 --eval-episodes 5 --num-threads 1
# Search space: rl_zoo3.hyperparams_opt.sample_dqn_params (gamma 1 - [1e-4, 0.03] log, batch
# 2^[2, 11], learning rate [1e-5, 2e-3] log, train_freq 1-10 with gradient_steps from
# subsample_steps, exploration fraction [0, 0.5] and final eps [0, 0.2], target update
# interval 1-20,000 log, net_arch small/medium/big). Budget: 8 trials of 50,000 steps per env.
# - Taxi-v4: best trial 8.8 mean return (trial 7, below); the next best 7.2, five of eight -200.
# - CSRL/PickupPlace-v0: all 8 trials -1000 (no delivery in 50,000 steps), so the search gives
#   no signal there; PickupPlace keeps the hand settings below (rl-zoo's own `default` DQN entry
#   fails too: with its short exploration the episodes hit the 1,000-step cap before a first
#   delivery, so these explore for half the run and train a wider network).
default: &dqn
  n_timesteps: !!float 3e5
  policy: 'MlpPolicy'
  learning_rate: !!float 5e-4
  batch_size: 128
  buffer_size: 200000
  learning_starts: 5000
  gamma: 0.99
  target_update_interval: 2000
  train_freq: 4
  gradient_steps: 1
  exploration_fraction: 0.5
  exploration_final_eps: 0.05
  policy_kwargs: "dict(net_arch=[256, 256])"

CSRL/PickupPlace-v0:
  <<: *dqn

CSRL/PickupPlace2-v0:
  <<: *dqn
  n_timesteps: !!float 1e6
  gamma: 0.999

CSRL/PickupPlaceN-v0:
  <<: *dqn
  n_timesteps: !!float 1e6
  env_kwargs:
    n_objects: 3
  gamma: 0.999

CSRL/Household-v0:
  <<: *dqn
  n_timesteps: !!float 1e6

Taxi-v4:  # the same features as CSRL's (the README's hierarchy wrapper); tuned, trial 7 of 8
  <<: *dqn
  n_timesteps: !!float 1e5
  env_wrapper: csrl_envs.taxi.TaxiHierarchy
  gamma: 0.9995474552737907
  batch_size: 2048
  learning_rate: 0.001328026981710512
  train_freq: 2
  gradient_steps: 1
  exploration_final_eps: 0.10906779580172798
  exploration_fraction: 0.4652279752065329
  target_update_interval: 897
  policy_kwargs: "dict(net_arch=[400, 300])"

# MiniGrid (Farama's minigrid, `pip install 'sb3-csrl[minigrid]'`). Ours, not tuned: rl_zoo3
# 2.9.2's dqn.yml has no MiniGrid entry. rl-zoo's MiniGrid ideas (its PPO minigrid-defaults):
# MiniGrid's env with its FlatObsWrapper, VecNormalize (`normalize: true`, with gamma), and the
# PPO entry's budget; the DQN settings are rl-zoo's usual small-discrete ones, with a long
# exploration (half the run) because only the goal pays.
MiniGrid-DoorKey-5x5-v0: &dqn-minigrid
  env_wrapper: minigrid.wrappers.FlatObsWrapper
  normalize: true
  n_timesteps: !!float 1e5  # as ppo.yml's entry of the env
  policy: 'MlpPolicy'
  learning_rate: !!float 2.5e-4
  batch_size: 64
  buffer_size: 100000
  learning_starts: 1000
  gamma: 0.99
  target_update_interval: 1000
  train_freq: 4
  gradient_steps: 1
  exploration_fraction: 0.5
  exploration_final_eps: 0.05

MiniGrid-DoorKey-8x8-v0:
  <<: *dqn-minigrid
  n_timesteps: !!float 1e6

MiniGrid-UnlockPickup-v0:
  <<: *dqn-minigrid
  n_timesteps: !!float 1e6

MiniGrid-DoorKey-6x6-v0:
  <<: *dqn-minigrid
  n_timesteps: !!float 1e6

MiniGrid-Unlock-v0:
  <<: *dqn-minigrid
  n_timesteps: !!float 1e5

MiniGrid-RedBlueDoors-6x6-v0:
  <<: *dqn-minigrid
  n_timesteps: !!float 1e6

MiniGrid-KeyCorridorS3R1-v0:
  <<: *dqn-minigrid
  n_timesteps: !!float 5e5
