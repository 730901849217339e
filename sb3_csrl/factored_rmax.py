"""The paper's factored baselines: Factored R-MAX and Factored epsilon-greedy.

Both learn the same count model as CSRL (:mod:`sb3_csrl.model`), but over a *given* dynamic
Bayesian network instead of the components and parents CSRL derives from the hierarchy
(Theorem 1): every feature is its own component, its parents under each action come from
the DBN (Guestrin et al. 2002; Strehl 2007). A state-action pair is known when every factor
it reads has been seen ``m`` times.

- :class:`FactoredRMAX`: R-MAX optimism, unknown pairs lead to the fictitious state worth
  ``r_max / (1 - gamma)``.
- :class:`FactoredEpsilonGreedy`: the same model without optimism; epsilon-greedy exploration.

Without ``task_selection`` they plan over all features (the flat algorithms of Fig. 6).
With it they run the hierarchy's tasks, each planned on its DBN model, and select tasks
like CSRL: ``task_selection="random"`` is the paper's "Factored R-MAX Random" (Fig. 7),
``task_selection="fixed_order"`` with ``composite_planning="flat"`` on the household is
Multi-FRMAX (Fig. 8, see :func:`csrl_envs.household.fixed_room_order`). The DBN comes
from ``env.metadata["csrl_dbn"]`` (every bundled environment carries its true one, see
:class:`sb3_csrl.HierarchyWrapper`) or from ``dbn=``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule

from sb3_csrl.common import split_policy_env
from sb3_csrl.csrl import CSRL
from sb3_csrl.hierarchy import Hierarchy, HierarchyError
from sb3_csrl.settings import CSRLSettings
from sb3_csrl.wrappers import find_dbn


class FactoredRMAX(CSRL):
    """Factored R-MAX: R-MAX over a given DBN (every feature a component, parents from the DBN).

    :param policy: the policy alias (``"TabularPolicy"``), or the env when ``env`` is omitted
    :param env: the environment (gymnasium env, VecEnv with any number of envs, or registered id)
    :param dbn: action name -> {feature name -> parent feature names} (default: the DBN the
        env carries); see :class:`sb3_csrl.Hierarchy` for the format. On pickup and place,
        ``dbn=csrl_envs.pickup_place.diuk_dbn()`` is the looser DBN Diuk, Cohen & Littman
        (2008) gave Factored R-MAX, the like-for-like set-up for their published numbers
    :param task_selection: ``None`` plans over all features (flat Factored R-MAX); otherwise
        the hierarchy's tasks run and are selected as in :class:`CSRL` (``"simulation"``,
        ``"smdp_rmax"``, ``"random"``, ``"fixed_order"``, ``"input_sets"``)
    :param kwargs: everything else as in :class:`CSRL` (``m``, ``gamma``, ``r_max``, ...): the
        same settings (:class:`sb3_csrl.settings.CSRLSettings`), with ``planning`` and
        ``exploration`` defaulting as above
    """

    default_exploration = "rmax"

    def __init__(
        self,
        policy: str | type[BasePolicy] | GymEnv = "TabularPolicy",
        env: GymEnv | str | None = None,
        dbn: Mapping[str, Mapping[str, Sequence[str]]] | None = None,
        task_selection: str | None = None,
        planning: str | None = None,
        hierarchy: Hierarchy | None = None,
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        policy, env = split_policy_env(type(self), policy, env)
        if isinstance(env, str):
            env = gym.make(env)
        if _init_setup_model and dbn is None and (hierarchy is None or hierarchy.dbn is None):
            dbn = find_dbn(env) if env is not None else None
            if dbn is None:
                raise HierarchyError(
                    f"{type(self).__name__} needs the environment's DBN: pass dbn={{action: {{feature: [parents]}}}} "
                    f"or wrap the env with sb3_csrl.HierarchyWrapper(env, hierarchy, dbn=...)"
                )
        if planning is None:
            planning = "global" if task_selection is None else "hierarchical"
        kwargs.setdefault("exploration", self.default_exploration)
        super().__init__(
            policy,
            env,
            task_selection=task_selection or "simulation",
            planning=planning,
            dbn=dbn,
            hierarchy=hierarchy,
            _init_setup_model=_init_setup_model,
            **kwargs,
        )


    @classmethod
    def _check_saved_kind(cls, raw: dict[str, Any], name: str) -> None:
        """A Factored R-MAX file holds the DBN it learned over (a CSRL file relabelled holds none)."""
        spec = raw.get("hierarchy_spec")
        if not isinstance(spec, dict) or not spec.get("dbn"):
            raise ValueError(
                f"{name} is labelled {raw.get(cls._algorithm_key())} but holds no DBN: it was not saved by "
                f"{cls.__name__} (a CSRL model is loaded with CSRL.load)"
            )


class FactoredEpsilonGreedy(FactoredRMAX):
    """Factored epsilon-greedy: the Factored R-MAX model without optimism.

    Unknown pairs are worth ``unknown_value`` (default 0: with this package's negative step
    rewards that is still above most real values, so states never tried look good until
    tried, as with zero-initialised value functions) and a random action of the running
    task is taken with probability ``epsilon`` (a float or an SB3 schedule, e.g.
    ``stable_baselines3.common.utils.LinearSchedule(1.0, 0.05, 0.1)``).
    """

    default_exploration = "epsilon_greedy"

    def __init__(
        self,
        policy: str | type[BasePolicy] | GymEnv = "TabularPolicy",
        env: GymEnv | str | None = None,
        epsilon: float | Schedule = CSRLSettings.epsilon,
        **kwargs: Any,
    ) -> None:
        super().__init__(policy, env, epsilon=epsilon, **kwargs)

