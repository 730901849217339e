# rl-zoo hyperparameters for SB3's PPO on sb3-csrl's environments, to compare with CSRL on the
# same observations (MultiDiscrete feature vectors, one-hot encoded by SB3's MlpPolicy).
#   python -m sb3_csrl.zoo train --algo ppo --env CSRL/PickupPlace-v0 -tb logs/tb
#
# Tuned with rl_zoo3 2.9.2's own optimizer:
#   python -m sb3_csrl.zoo train --algo ppo --env ENV -optimize --n-trials 8 --n-timesteps 50000 \
#       --sampler tpe --pruner median --n-evaluations 2 --eval-episodes 5 --num-threads 1
# Search space: rl_zoo3.hyperparams_opt.sample_ppo_params (batch 2^[2, 10], n_steps 2^[5, 12],
# gamma 1 - [1e-4, 0.03] log, GAE lambda 1 - [1e-4, 0.1] log, learning rate [1e-5, 2e-3] log,
# entropy [1e-8, 0.1] log, clip 0.1-0.4, epochs 1/5/10/20, max grad norm 0.3-2, net_arch
# tiny/small/medium, tanh/relu). Budget: 8 trials of 50,000 steps per env (6 completed on
# PickupPlace, 7 on Taxi). Outcome: no trial delivered anything, on either env (every trial
# -1000 on PickupPlace, -200 on Taxi), so the search gives no signal; PPO keeps the hand settings
# below: eight environments in parallel (n_envs) and a high entropy bonus, so that the 1,000-step
# episodes still reach their first deliveries.
default: &ppo
  n_timesteps: !!float 3e5
  policy: 'MlpPolicy'
  n_envs: 8
  n_steps: 256
  batch_size: 256
  n_epochs: 4
  learning_rate: !!float 3e-4
  gamma: 0.99
  gae_lambda: 0.95
  ent_coef: 0.05
  clip_range: 0.2
  policy_kwargs: "dict(net_arch=[256, 256])"

CSRL/PickupPlace-v0:
  <<: *ppo

CSRL/PickupPlace2-v0:
  <<: *ppo
  n_timesteps: !!float 1e6
  gamma: 0.999

CSRL/PickupPlaceN-v0:
  <<: *ppo
  n_timesteps: !!float 1e6
  env_kwargs:
    n_objects: 3
  gamma: 0.999

CSRL/Household-v0:
  <<: *ppo
  n_timesteps: !!float 1e6

Taxi-v4:  # the same features as CSRL's (the README's hierarchy wrapper)
  <<: *ppo
  n_timesteps: !!float 1e5
  env_wrapper: csrl_envs.taxi.TaxiHierarchy

# MiniGrid (Farama's minigrid, `pip install 'sb3-csrl[minigrid]'`): rl_zoo3 2.9.2's own entries
# as it ships them (rl_zoo3/hyperparams/ppo.yml, "Following https://github.com/lcswillems/rl-starter-files"),
# on MiniGrid's envs with rl-zoo's observation wrapper. `normalize: true` is rl-zoo's VecNormalize
# of observations and rewards, with the entry's gamma; the recorded returns stay MiniGrid's own.
MiniGrid-Empty-Random-5x5-v0: &minigrid-defaults
  env_wrapper: minigrid.wrappers.FlatObsWrapper # See GH/1320#issuecomment-1421108191
  normalize: true
  n_envs: 8 # number of environment copies running in parallel
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  n_steps: 128 # batch size is n_steps * n_env
  batch_size: 64 # Number of training minibatches per update
  gae_lambda: 0.95 #  Factor for trade-off of bias vs variance for Generalized Advantage Estimator
  gamma: 0.99
  n_epochs: 10 #  Number of epoch when optimizing the surrogate
  ent_coef: 0.0 # Entropy coefficient for the loss calculation
  learning_rate: 2.5e-4 # The learning rate, it can be a function
  clip_range: 0.2 # Clipping parameter, it can be a function

MiniGrid-FourRooms-v0:
  <<: *minigrid-defaults
  n_timesteps: !!float 5e6
  n_steps: 512

MiniGrid-DoorKey-5x5-v0:
  <<: *minigrid-defaults
  n_timesteps: !!float 1e5

MiniGrid-MultiRoom-N4-S5-v0:
  <<: *minigrid-defaults
  n_timesteps: !!float 1e7 # Unsolved

MiniGrid-Fetch-5x5-N2-v0:
  <<: *minigrid-defaults
  n_timesteps: !!float 5e6

MiniGrid-GoToDoor-5x5-v0:
  <<: *minigrid-defaults
  n_timesteps: !!float 5e6

MiniGrid-PutNear-6x6-N2-v0:
  <<: *minigrid-defaults
  n_timesteps: !!float 1e7

MiniGrid-RedBlueDoors-6x6-v0:
  <<: *minigrid-defaults
  n_timesteps: !!float 1e6
  n_steps: 512

MiniGrid-LockedRoom-v0:
  <<: *minigrid-defaults
  n_timesteps: !!float 1e7 # Unsolved

MiniGrid-KeyCorridorS3R1-v0:
  <<: *minigrid-defaults
  n_timesteps: !!float 5e5

MiniGrid-Unlock-v0:
  <<: *minigrid-defaults

MiniGrid-ObstructedMaze-2Dlh-v0:
  <<: *minigrid-defaults
  n_timesteps: !!float 1e7 # Unsolved

# Ours, not rl-zoo's: rl_zoo3 2.9.2 ships no entry for these; minigrid-defaults with a budget of
# 1e6 steps (10x DoorKey-5x5's, as rl-zoo gives the larger RedBlueDoors-6x6); DoorKey-6x6 likewise.
MiniGrid-DoorKey-8x8-v0:
  <<: *minigrid-defaults
  n_timesteps: !!float 1e6

MiniGrid-UnlockPickup-v0:
  <<: *minigrid-defaults
  n_timesteps: !!float 1e6

MiniGrid-DoorKey-6x6-v0:
  <<: *minigrid-defaults
  n_timesteps: !!float 1e6
