# rl-zoo hyperparameters for CSRL (sb3_csrl.CSRL), one entry per environment id.
#   python -m sb3_csrl.zoo train --algo csrl --env CSRL/PickupPlace-v0
# rl-zoo reads n_timesteps, n_envs, normalize, frame_stack, env_wrapper, vec_env_wrapper,
# callback, env_kwargs and monitor_kwargs itself; every other key goes to the constructor.
# The tabular algorithms use n_timesteps, env_kwargs, env_wrapper, callback and monitor_kwargs.
# They cannot use n_envs > 1 (ValueError: "... learns one tabular model from a single stream of
# experience, but got a VecEnv with 2 environments"), normalize (VecNormalize refuses
# MultiDiscrete observations; with norm_obs: false it rescales rewards, which r_max knows
# nothing of) or frame_stack (VecFrameStack needs Box observations). A key the constructor
# does not know stops the launcher with the key and the accepted ones named.
CSRL/PickupPlace-v0:
  n_timesteps: 50000
  policy: 'TabularPolicy'
  m: 1
  gamma: 0.99

CSRL/PickupPlace2-v0:
  n_timesteps: 60000
  policy: 'TabularPolicy'
  m: 1
  gamma: 0.999

CSRL/PickupPlaceN-v0:  # three objects (n_objects 1..8)
  n_timesteps: 100000
  policy: 'TabularPolicy'
  env_kwargs:
    n_objects: 3
  m: 1
  gamma: 0.999

CSRL/Household-v0:  # Multi-CSRL
  n_timesteps: 60000
  policy: 'TabularPolicy'
  m: 1
  gamma: 0.99

Taxi-v4:  # gymnasium's taxi with the README's Get/Put hierarchy
  n_timesteps: 15000
  policy: 'TabularPolicy'
  env_wrapper: csrl_envs.taxi.TaxiHierarchy
  m: 1
  gamma: 0.99

FrozenLake8x8-v1:  # no hierarchy: the flat default (R-MAX); FrozenLake declares no r_max
  n_timesteps: 200000
  policy: 'TabularPolicy'
  m: 20
  gamma: 0.99
  r_max: 1.0

# MiniGrid (the extra sb3-csrl[minigrid]), MiniGrid's random layouts as symbolic features with
# their hierarchies (csrl_envs.minigrid); the budgets are the steps after which CSRL (seed 0) is
# within 0.0005 of MiniGrid's optimal return from every start of every layout (docs/environments/).
CSRL/MiniGrid-DoorKey-5x5-v0:
  n_timesteps: 2000
  policy: 'TabularPolicy'
  m: 1
  gamma: 0.99

CSRL/MiniGrid-DoorKey-6x6-v0:
  n_timesteps: 30000
  policy: 'TabularPolicy'
  m: 1
  gamma: 0.99

CSRL/MiniGrid-DoorKey-8x8-v0:  # about 90 s and 1.1 GB
  n_timesteps: 300000
  policy: 'TabularPolicy'
  m: 1
  gamma: 0.99

CSRL/MiniGrid-Unlock-v0:
  n_timesteps: 40000
  policy: 'TabularPolicy'
  m: 1
  gamma: 0.99

CSRL/MiniGrid-UnlockPickup-v0:  # within 0.01: the hierarchy's own cost (its card); about 6 GB
  n_timesteps: 100000
  policy: 'TabularPolicy'
  m: 1
  gamma: 0.99

CSRL/MiniGrid-RedBlueDoors-6x6-v0:
  n_timesteps: 20000
  policy: 'TabularPolicy'
  m: 1
  gamma: 0.99

CSRL/MiniGrid-KeyCorridorS3R1-v0:  # within 0.0067: the hierarchy's own cost (its card)
  n_timesteps: 2000
  policy: 'TabularPolicy'
  m: 1
  gamma: 0.99

CSRL/MiniGrid-Empty-Random-5x5-v0:  # no hierarchy: the flat default
  n_timesteps: 1000
  policy: 'TabularPolicy'
  m: 1
  gamma: 0.99
