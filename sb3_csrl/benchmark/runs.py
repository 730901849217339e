"""One benchmark run: an algorithm trained on an env with one seed, every episode recorded.

A :class:`RunSpec` is plain data (it travels to worker processes and Ray workers); :func:`execute`
trains the algorithm it names, as any user would (CSRL and its baselines with their settings,
SB3's DQN and PPO with their packaged rl-zoo hyperparameters), and returns a JSON-able record:
per episode its return, length, cumulative environment steps and wall time, and what the
run's ``check`` measures on the trained model.
"""

from __future__ import annotations

import gc
import hashlib
import importlib
import json
import os
import resource
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, CallbackList

from sb3_csrl.benchmark.metrics import crossed


RECORD_FORMAT = 1
"""The version of what :func:`execute` records for a spec: bump it when a change to the code
changes the results of the same spec (a check measured differently, a new field), so that
results stored before are run again, not reused."""


@dataclass
class RunSpec:
    """What one run trains and measures.

    :param suite: the suite the run belongs to (``fig6``, ...)
    :param algorithm: the row label (``csrl``, ``factored_rmax``, ``random_selection``, ``dqn``, ...)
    :param env: the env label (``PickupPlace``, ``Taxi``, ``N3``, ...)
    :param seed: the seed of the algorithm and its env
    :param cls: the class to train: one of :data:`sb3_csrl.ALGORITHMS`' classes by name, or
        ``"DQN"`` / ``"PPO"`` (SB3)
    :param settings: constructor keywords (plain JSON)
    :param objects: constructor keywords given as ``"module:attribute"`` (a callable such as
        Multi-FRMAX's room order), imported in the worker
    :param env_id: the registered gymnasium id
    :param env_kwargs: keywords of ``gym.make``
    :param wrapper: an env wrapper class as ``"module:Class"`` (Taxi's hierarchy), or ``None``
    :param n_envs: parallel envs: PPO's from its rl-zoo entry; the tabular rows' from
        ``--n-envs`` or, in a ``vec`` row, PPO's (one model learns from every env's steps)
    :param episodes: stop after this many episodes, or
    :param steps: after this many environment steps
    :param check: what to measure on the model: ``"exact"`` (steps until the exploring greedy
        policy and the deployment policy are optimal from every start, on pickup and place's
        exact dense model, and both policies' exact returns after 5,000 steps), ``"gaps"`` (the
        greedy gap on 200 fixed two-object starts at the end), ``"gaps_optimal"`` (also the steps until
        the deployment policy is optimal from all of them: the discounted optimum of what the
        env pays, with the learner's gamma), ``"toy_text"`` (the greedy start value
        on a toy-text env's true model), ``"converge"`` (stop once the last 50 episodes are
        within 5% of ``optimal``), ``"memory"`` (resident memory every 5,000 steps), ``"success"``
        (MiniGrid: the tabular rows' final optimality gap, exact, from the registry; the success
        rates are read off the episodes) or ``None``
    :param optimal: the env's optimal mean return (for ``"converge"``)
    :param normalize: DQN and PPO: VecNormalize's keywords (rl-zoo's ``normalize``, with the
        algorithm's gamma) around the vectorized envs, or ``None``: none
    """

    suite: str
    algorithm: str
    env: str
    seed: int
    cls: str
    settings: dict[str, Any] = field(default_factory=dict)
    objects: dict[str, str] = field(default_factory=dict)
    env_id: str = "CSRL/PickupPlace-v0"
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    wrapper: str | None = None
    n_envs: int = 1
    episodes: int | None = None
    steps: int | None = None
    check: str | None = None
    optimal: float | None = None
    normalize: dict[str, Any] | None = None

    @property
    def key(self) -> str:
        """The run's name: ``suite/algorithm/env/seed<k>`` (its error report is kept under it)."""
        return f"{self.suite}/{self.algorithm}/{self.env}/seed{self.seed}"

    @property
    def digest(self) -> str:
        """A short hash of every field that changes the run's result, and of :data:`RECORD_FORMAT`:
        a stored result is reused only by a spec with the same digest. ``optimal`` is left out:
        it follows from the env (hashed) and, as a float, may differ in its last digit between machines;
        so are the fields of :data:`HASHED_WHEN_SET` at ``None`` (the digests of the specs from before them stay)."""
        fields = {k: v for k, v in asdict(self).items() if k != "optimal" and not (k in HASHED_WHEN_SET and v is None)}
        text = json.dumps({"format": RECORD_FORMAT, **fields}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:10]


HASHED_WHEN_SET = ("normalize",)
""":class:`RunSpec` fields added after :data:`RECORD_FORMAT` 1, left out of the digest at ``None``."""


def resolve(path: str) -> Any:
    """The object a ``"module:attribute"`` string names, or what it returns for
    ``"module:function()"`` (a DBN or a task order built by a function)."""
    module, _, name = path.partition(":")
    if name.endswith("()"):
        return getattr(importlib.import_module(module), name[:-2])()
    return getattr(importlib.import_module(module), name)


class EpisodeRecorder(BaseCallback):
    """Every finished episode (of any of the vectorized envs): return, length, cumulative env
    steps and wall time without ``pause`` (time spent measuring, not learning); stops after
    ``max_episodes``."""

    def __init__(self, max_episodes: int | None = None) -> None:
        super().__init__()
        self.max_episodes = max_episodes
        self.returns: list[float] = []
        self.lengths: list[int] = []
        self.steps: list[int] = []
        self.walls: list[float] = []
        self.start = time.perf_counter()
        self.pause = 0.0

    def _on_training_start(self) -> None:
        self.start = time.perf_counter()

    def _on_step(self) -> bool:
        for done, info in zip(self.locals["dones"], self.locals["infos"]):
            if done and "episode" in info:
                self.returns.append(float(info["episode"]["r"]))
                self.lengths.append(int(info["episode"]["l"]))
                self.steps.append(int(self.num_timesteps))
                self.walls.append(time.perf_counter() - self.start - self.pause)
        return self.max_episodes is None or len(self.returns) < self.max_episodes


class ConvergenceStop(BaseCallback):
    """Stop once the mean return of the last ``window`` episodes reaches ``target``."""

    def __init__(self, recorder: EpisodeRecorder, target: float, window: int = 50) -> None:
        super().__init__()
        self.recorder, self.target, self.window = recorder, target, window
        self.converged_at: int | None = None

    def _on_step(self) -> bool:
        returns = self.recorder.returns
        if len(returns) >= self.window and np.mean(returns[-self.window:]) >= self.target:
            self.converged_at = len(returns)
            return False
        return True


class MemorySampler(BaseCallback):
    """Every ``every`` steps: resident memory (from /proc), known fraction, cached outcomes."""

    def __init__(self, every: int = 5_000) -> None:
        super().__init__()
        self.every = every
        self.rows: list[list[float]] = []

    def _on_step(self) -> bool:
        if crossed(self, self.every):
            core = self.model.core
            cached = sum(len(sel.cache) for sel in core.selections.values())
            self.rows.append([self.num_timesteps, self.model._episode_num, core.model.known_fraction(), resident_mb(), cached])
        return True


def resident_mb() -> float:
    """The process's resident memory now, in MB."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def make_model(spec: RunSpec, tensorboard_log: str | None):
    """The algorithm of ``spec`` on its env, as a user would build it."""
    import sb3_csrl  # registers the environments in the worker

    settings = {**spec.settings, **{k: resolve(v) for k, v in spec.objects.items()}}
    if spec.cls in ("DQN", "PPO"):
        import stable_baselines3
        import torch
        from stable_baselines3.common.env_util import make_vec_env

        # One thread per run, as rl_zoo3's --num-threads 1: W workers use W cores, not W x cores,
        # and a run computes the same floats whichever worker or Ray node ran it.
        torch.set_num_threads(1)

        wrapper = resolve(spec.wrapper) if spec.wrapper else None
        # Monitor wraps each env inside ``wrapper`` and VecNormalize: the recorded returns are the env's own.
        env = make_vec_env(spec.env_id, n_envs=spec.n_envs, seed=spec.seed, env_kwargs=spec.env_kwargs, wrapper_class=wrapper)
        if spec.normalize is not None:  # as rl-zoo's ExperimentManager for a config's `normalize`
            from stable_baselines3.common.vec_env import VecNormalize

            env = VecNormalize(env, **spec.normalize)
        if isinstance(settings.get("policy_kwargs"), str):
            settings["policy_kwargs"] = eval(settings["policy_kwargs"], {"dict": dict})  # rl-zoo's own convention
        policy = settings.pop("policy", "MlpPolicy")
        return getattr(stable_baselines3, spec.cls)(policy, env, seed=spec.seed, tensorboard_log=tensorboard_log, verbose=0, **settings)
    if spec.n_envs > 1:
        from stable_baselines3.common.env_util import make_vec_env

        wrapper = resolve(spec.wrapper) if spec.wrapper else None
        env = make_vec_env(spec.env_id, n_envs=spec.n_envs, seed=spec.seed, env_kwargs=spec.env_kwargs, wrapper_class=wrapper)
    else:
        env = gym.make(spec.env_id, **spec.env_kwargs)
        if spec.wrapper:
            env = resolve(spec.wrapper)(env)
    return sb3_csrl.ALGORITHMS[_algorithm_id(spec.cls)](env, seed=spec.seed, tensorboard_log=tensorboard_log, **settings)


def _algorithm_id(cls: str) -> str:
    import sb3_csrl

    for algo, klass in sb3_csrl.ALGORITHMS.items():
        if klass.__name__ == cls:
            return algo
    raise ValueError(f"unknown algorithm class {cls!r}; choose from {[k.__name__ for k in sb3_csrl.ALGORITHMS.values()]}, DQN, PPO")


def execute(spec: RunSpec, out: str | None = None) -> dict[str, Any]:
    """Train the run of ``spec`` and measure it; TensorBoard logs go to ``out/tb`` if given.

    What the process holds before the run (the imported libraries' objects, about 230,000) is
    frozen out of Python's cyclic collector first (``gc.freeze``, after collecting what earlier
    runs left): each full collection scanned all of it, 80-130 ms, about 0.5 s of an R-MAXQ run
    and 0.1 s of the others on pickup and place. The run's own objects are collected as usual;
    no result depends on when a collection runs."""
    gc.collect()
    gc.freeze()
    tensorboard_log = os.path.join(out, "tb", spec.suite, spec.env) if out else None
    model = make_model(spec, tensorboard_log)
    recorder = EpisodeRecorder(spec.episodes)
    callbacks: list[BaseCallback] = [recorder]
    optimality = convergence = memory = gaps = None
    if spec.check == "exact":
        from csrl_envs.pickup_place import pickup_place_exact_model
        from sb3_csrl.benchmark.metrics import OptimalityCallback

        optimality = OptimalityCallback(pickup_place_exact_model())  # the dense model, whatever the env pays
        callbacks.append(optimality)
    elif spec.check == "gaps_optimal":
        from csrl_envs.pickup_place_n import sample_start_states
        from sb3_csrl.benchmark.metrics import GapCallback

        # optimal: the discounted optimum of what the env pays (with the learner's gamma)
        gaps = GapCallback(sample_start_states(2, 200, np.random.default_rng(12345)), gamma=model.gamma, sparse=bool(spec.env_kwargs.get("sparse", False)))
        callbacks.append(gaps)
    elif spec.check == "converge":
        convergence = ConvergenceStop(recorder, spec.optimal - 0.05 * abs(spec.optimal))
        callbacks.append(convergence)
    elif spec.check == "memory":
        memory = MemorySampler()
        callbacks.append(memory)
    steps = spec.steps if spec.steps is not None else 10**12
    model.learn(steps, callback=CallbackList(callbacks), tb_log_name=f"{spec.algorithm}_seed{spec.seed}")
    for check in (optimality, gaps):
        if check is not None:
            recorder.pause += check.check_time
    record: dict[str, Any] = {
        "spec": asdict(spec),
        "digest": spec.digest,
        "episodes": {"return": recorder.returns, "length": recorder.lengths, "steps": recorder.steps, "wall": recorder.walls},
        "steps": int(model.num_timesteps),
        "wall": time.perf_counter() - recorder.start - recorder.pause,
        "peak_memory_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    if optimality is not None:
        from sb3_csrl.benchmark.metrics import is_optimal

        record["steps_to_optimal"] = optimality.steps_to_optimal
        record["steps_to_optimal_deployed"] = optimality.steps_to_optimal_deployed
        record["compared"] = {str(k): v for k, v in optimality.compared.items()}
        record["final_optimal"] = bool(is_optimal(model, optimality.exact, optimality.optimal))
        record["final_optimal_deployed"] = bool(is_optimal(model, optimality.exact, optimality.optimal, deterministic=True))
    if spec.check in ("gaps", "gaps_optimal"):
        from csrl_envs.pickup_place_n import sample_start_states
        from sb3_csrl.benchmark.metrics import greedy_gaps

        if gaps is not None:
            record["steps_to_optimal_deployed"] = gaps.steps_to_optimal_deployed
        final = greedy_gaps(model, sample_start_states(2, 200, np.random.default_rng(12345)))
        record["greedy_gap"] = float(np.mean(final))
        record["optimal_starts"] = float(np.mean(final <= 1e-9))
    if spec.check == "toy_text":
        from csrl_envs.exact import TabularMDP

        env = gym.make(spec.env_id, **spec.env_kwargs)
        mdp = TabularMDP.from_toy_text(env)
        gamma = model.gamma
        policy = model.predict(np.arange(env.observation_space.n), deterministic=True)[0]
        record["greedy_start_value"] = mdp.start_value(mdp.policy_values(policy, gamma))
        record["optimal_start_value"] = mdp.start_value(mdp.optimal_values(gamma))
    if spec.check == "success" and spec.cls not in ("DQN", "PPO"):  # DQN and PPO run on MiniGrid's own env: no exact model
        from csrl_envs.registry import bundled_env

        record["optimality_gap"] = bundled_env(spec.env_id).optimality_gap(model, gym.make(spec.env_id, **spec.env_kwargs))
    if convergence is not None:
        record["converged_at"] = convergence.converged_at
        record["simulations"] = float(model.core.stats()["simulations"])
    if memory is not None:
        record["memory"] = memory.rows
    return record
