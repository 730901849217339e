"""The condition language of hierarchies: input sets, goals and MAXQ terminations.

A condition is plain data on named feature values, so that hierarchies serialize to JSON
and travel inside a saved model: ``{"held": 0, "robot": [3, 4]}`` means held == 0 AND robot
in {3, 4}; ``{"any": [c1, c2]}`` is an OR, ``{"not": c}`` a negation, ``None`` is always
true. :func:`condition_mask` evaluates one over many states at once; :class:`TruthTable` holds
one's truth over every value of the few features it reads, for conditions asked of many states
again and again (Algorithm 2's ``applicable_fn``).
"""

from __future__ import annotations

import base64
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple, Union

import numpy as np

from sb3_csrl.errors import HierarchyError
from sb3_csrl.tabular import mixed_radix

#: A condition on feature values. ``{"held": 0, "robot": [3, 4]}`` means held == 0 AND
#: robot in {3, 4}; ``{"any": [c1, c2]}`` is an OR, ``{"not": c}`` a negation, ``None`` is
#: always true. A callable ``f(columns) -> bool array`` (``columns`` maps feature names to
#: integer arrays) is an escape hatch: it is saved with cloudpickle, so loading a model that
#: uses one needs the same code importable, and the saved file is no longer plain JSON.
Condition = Union[None, Mapping[str, Any], Callable[[Mapping[str, np.ndarray]], np.ndarray]]



def condition_features(cond: Condition) -> set[str] | None:
    """Feature names a declarative condition reads (``None`` for a callable: unknown)."""
    if cond is None:
        return set()
    if callable(cond):
        return None
    out: set[str] = set()
    for key, value in cond.items():
        if key == "any":
            for sub in value:
                sub_features = condition_features(sub)
                if sub_features is None:
                    return None
                out |= sub_features
        elif key == "not":
            sub_features = condition_features(value)
            if sub_features is None:
                return None
            out |= sub_features
        else:
            out.add(key)
    return out


def condition_mask(cond: Condition, columns: Mapping[str, np.ndarray], size: int) -> np.ndarray:
    """Vectorized truth of ``cond`` over ``size`` states given as feature columns."""
    if cond is None:
        return np.ones(size, dtype=bool)
    if callable(cond):
        return np.broadcast_to(np.asarray(cond(columns), dtype=bool), (size,)).copy()
    mask = np.ones(size, dtype=bool)
    for key, value in cond.items():
        if key == "any":
            sub = np.zeros(size, dtype=bool)
            for c in value:
                sub |= condition_mask(c, columns, size)
            mask &= sub
        elif key == "not":
            mask &= ~condition_mask(value, columns, size)
        elif isinstance(value, (list, tuple)):
            mask &= np.isin(columns[key], np.asarray(value, dtype=np.int64))
        else:
            mask &= columns[key] == int(value)
    return mask


#: The most combinations of feature values a :class:`TruthTable` covers (64k booleans).
TRUTH_TABLE_SIZE = 1 << 16


class TruthTable(NamedTuple):
    """A truth over states that reads only the features ``positions``: ``table[code]``, where
    ``code`` is the mixed-radix code (``strides``) of a state's values of those features."""

    positions: np.ndarray  # int64 [k]: the features read, by position in the state vector
    strides: np.ndarray  # int64 [k]
    table: np.ndarray  # bool [prod of the features' cardinalities]

    def __call__(self, states: np.ndarray) -> np.ndarray:
        """The truth at each row of ``states`` [N, n_features] (any integer dtype), as a bool [N]."""
        return self.table[states[:, self.positions] @ self.strides]


def truth_table(
    truth: Callable[[Mapping[str, np.ndarray], int], np.ndarray],
    names: Sequence[str],
    nvec: Sequence[int],
    positions: Sequence[int],
    limit: int = TRUTH_TABLE_SIZE,
) -> TruthTable | None:
    """The :class:`TruthTable` of ``truth(columns, size)`` (vectorized like :func:`condition_mask`,
    and reading only the features ``positions`` of ``names``), found by asking it of every
    combination of those features' values once; ``None`` if there are more than ``limit``."""
    positions = sorted(set(int(p) for p in positions))
    sizes = [int(nvec[p]) for p in positions]
    size = int(np.prod(sizes, dtype=np.float64)) if sizes else 1
    if size > limit:
        return None
    combos = np.indices(sizes, dtype=np.int64).reshape(len(sizes), size)  # C order: the last feature fastest
    strides = mixed_radix(sizes)
    table = np.asarray(truth({names[p]: combos[i] for i, p in enumerate(positions)}, size), dtype=bool)
    return TruthTable(np.array(positions, dtype=np.int64), strides, np.broadcast_to(table, (size,)).copy())


def condition_to_json(cond: Condition) -> Any:
    """Plain JSON for a condition (numpy integers become ints; a callable is cloudpickled)."""
    if cond is None:
        return None
    if callable(cond):
        import cloudpickle

        return {"__callable__": base64.b64encode(cloudpickle.dumps(cond)).decode("ascii")}
    out: dict[str, Any] = {}
    for key, value in cond.items():
        if key == "any":
            out[key] = [condition_to_json(c) for c in value]
        elif key == "not":
            out[key] = condition_to_json(value)
        elif isinstance(value, (list, tuple, np.ndarray)):
            out[key] = [int(v) for v in value]
        else:
            out[key] = int(value)
    return out


def condition_from_json(data: Any, allow_callables: bool = False, where: str = "a condition") -> Condition:
    """The condition a JSON value describes. A cloudpickled callable (the escape hatch) is
    unpickled only with ``allow_callables=True``: unpickling runs code from the file."""
    if isinstance(data, dict) and "__callable__" in data:
        if not allow_callables:
            raise HierarchyError(
                f"{where} is a pickled callable; unpickling it would run code from the file. Pass "
                f"allow_callables=True if you trust its source (loading a model: load(..., safe=False))"
            )
        import cloudpickle

        return cloudpickle.loads(base64.b64decode(data["__callable__"]))
    if isinstance(data, dict):
        for key, value in data.items():
            if key == "any":
                data = {**data, key: [condition_from_json(c, allow_callables, where) for c in value]}
            elif key == "not":
                data = {**data, key: condition_from_json(value, allow_callables, where)}
    return data


def condition_satisfiable(cond: Condition, features: Mapping[str, int], limit: int = 1 << 20) -> bool | None:
    """Whether some assignment of the features ``cond`` reads makes it true (``None``: not
    known, for a callable or more than ``limit`` assignments)."""
    names = condition_features(cond)
    if names is None:
        return None
    names = sorted(names)
    sizes = [int(features[n]) for n in names]
    if np.prod(sizes, dtype=np.float64) > limit:
        return None
    if not names:
        return bool(condition_mask(cond, {}, 1)[0])
    grid = np.indices(sizes).reshape(len(names), -1)
    return bool(condition_mask(cond, dict(zip(names, grid)), grid.shape[1]).any())


def check_condition(cond: Condition, where: str, features: Mapping[str, int], allowed: Sequence[str]) -> None:
    """Raise if a declarative condition names an unknown feature, one outside ``allowed``
    or a value outside the feature's range."""
    if cond is None or callable(cond):
        return
    if not isinstance(cond, Mapping):
        raise HierarchyError(f"{where}: a condition must be a dict, None or a callable, got {cond!r}")
    for key, value in cond.items():
        if key == "any":
            for sub in value:
                check_condition(sub, where, features, allowed)
            continue
        if key == "not":
            check_condition(value, where, features, allowed)
            continue
        if key not in features:
            raise HierarchyError(f"{where}: unknown feature {key!r} (features: {list(features)})")
        if key not in allowed:
            raise HierarchyError(f"{where}: feature {key!r} is not among the relevant features {list(allowed)}")
        values = value if isinstance(value, (list, tuple)) else [value]
        for v in values:
            if not (isinstance(v, (int, np.integer)) and 0 <= int(v) < features[key]):
                raise HierarchyError(
                    f"{where}: value {v!r} of feature {key!r} is outside 0..{features[key] - 1}"
                )


# -- pseudo-rewards (MAXQ's R~ on a task's goal states) ------------------------------------

#: A pseudo-reward on the goal states of a task (Dietterich's R~): a number (every goal
#: state), or rules ``[(condition, value), ...]`` on the task's features, the first whose
#: condition holds giving the value (0 where none does). ``None``: no pseudo-reward.
PseudoReward = Union[None, float, Sequence[tuple[Condition, float]]]


def _rules(spec: PseudoReward) -> list[tuple[Condition, float]]:
    if spec is None:
        return []
    if isinstance(spec, (int, float, np.integer, np.floating)) and not isinstance(spec, bool):
        return [(None, float(spec))]
    return [(cond, float(value)) for cond, value in spec]


def check_pseudo_reward(spec: PseudoReward, where: str, features: Mapping[str, int], allowed: Sequence[str]) -> PseudoReward:
    """``spec`` in its canonical form (a float, or a list of ``(condition, float)`` pairs), or
    a HierarchyError naming the task and what is wrong."""
    if spec is None:
        return None
    if isinstance(spec, bool) or isinstance(spec, (str, Mapping)):
        raise HierarchyError(f"{where}: a pseudo-reward must be a number or a list of (condition, value) pairs, got {spec!r}")
    if isinstance(spec, (int, float, np.integer, np.floating)):
        value = float(spec)
        if not np.isfinite(value):
            raise HierarchyError(f"{where}: the pseudo-reward must be finite, got {spec!r}")
        return value
    try:
        rules = list(spec)
    except TypeError:
        raise HierarchyError(f"{where}: a pseudo-reward must be a number or a list of (condition, value) pairs, got {spec!r}") from None
    out = []
    for i, rule in enumerate(rules):
        if isinstance(rule, (str, Mapping)) or not hasattr(rule, "__len__") or len(rule) != 2:
            raise HierarchyError(f"{where}: pseudo-reward rule {i} must be a (condition, value) pair, got {rule!r}")
        cond, value = rule
        check_condition(cond, f"{where} pseudo-reward rule {i}", features, allowed)
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or not np.isfinite(float(value)):
            raise HierarchyError(f"{where}: pseudo-reward rule {i} must give a finite number, got {value!r}")
        out.append((cond, float(value)))
    return out


def pseudo_reward_values(spec: PseudoReward, columns: Mapping[str, np.ndarray], size: int) -> np.ndarray:
    """The pseudo-reward of ``size`` states given as feature columns (the first rule that holds; 0 where none)."""
    out = np.zeros(size, dtype=np.float64)
    unset = np.ones(size, dtype=bool)
    for cond, value in _rules(spec):
        hit = unset & condition_mask(cond, columns, size)
        out[hit] = value
        unset &= ~hit
    return out


def pseudo_reward_to_json(spec: PseudoReward) -> Any:
    """Plain JSON for a pseudo-reward: a number, or a list of ``[condition, value]`` pairs."""
    if spec is None or isinstance(spec, float):
        return spec
    return [[condition_to_json(cond), float(value)] for cond, value in _rules(spec)]


def pseudo_reward_from_json(data: Any, allow_callables: bool = False, where: str = "a pseudo-reward") -> PseudoReward:
    """The pseudo-reward a JSON value describes (callable conditions as in :func:`condition_from_json`)."""
    if data is None or isinstance(data, (int, float)) and not isinstance(data, bool):
        return data
    if not isinstance(data, list):
        raise HierarchyError(f"{where} must be a number or a list of [condition, value] pairs, got {data!r}")
    rules = []
    for rule in data:
        if not isinstance(rule, list) or len(rule) != 2:
            raise HierarchyError(f"{where}: each rule must be a [condition, value] pair, got {rule!r}")
        rules.append((condition_from_json(rule[0], allow_callables, where), rule[1]))
    return rules


def describe_pseudo_reward(spec: PseudoReward) -> str:
    """A pseudo-reward in one line, for ``describe()``."""
    rules = _rules(spec)
    if len(rules) == 1 and rules[0][0] is None:
        return f"{rules[0][1]:g} at every goal state"
    parts = [f"{value:g} where {'always' if cond is None else ('<callable>' if callable(cond) else condition_to_json(cond))}" for cond, value in rules]
    return "; ".join(parts) + " (first that holds; else 0)"
