"""The shared env test: every entry of the registry of bundled environments
(:data:`csrl_envs.BUNDLED_ENVS`) passes the same checks, so adding an environment is its module,
its card and one registry entry.

- registered with gymnasium as the entry says, carrying a hierarchy that fits its spaces, its
  DBN and its MAXQ hierarchy;
- ``check_env`` and every render mode (``"ansi"``, ``"rgb_array"``, ``"human"``);
- the exact optimum the tables give, reproduced;
- every algorithm's ``predict`` total on every state (all of a small space; of a large one a
  sample and its goal states), before and after some learning, both policies;
- CSRL learning the optimum (the big environments under ``slow``);
- the card's page present and wired into the docs; the README's table the registry's.
"""

from __future__ import annotations

import dataclasses
import importlib
import re
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import csrl_envs
from conftest import trained_csrl
from test_docs import python_blocks
from csrl_envs.registry import BUNDLED_ENVS, README_LINKS, BundledEnv, env_table, readme_table
import sb3_csrl
from sb3_csrl import CSRL, RMAXQ, FactoredEpsilonGreedy, FactoredRMAX, HierarchyError
from sb3_csrl.wrappers import DBN_METADATA_KEY, MAXQ_METADATA_KEY, find_hierarchy

ROOT = Path(__file__).resolve().parent.parent
MODES = ["ansi", "rgb_array", "human"]
# name: (class, settings): every algorithm of sb3_csrl.ALGORITHMS; the Factored R-MAX baselines
# as the benchmark runs them (the DBN inside each of the hierarchy's tasks), and flat (one
# model over all features) where the joint space is small: flat planning is over the joint
# space (PickupPlace2's 3.7 million feature vectors take about 4 GB; README, Limits).
ALGORITHMS = {cls.__name__: (cls, {}) for cls in sb3_csrl.ALGORITHMS.values()}
for _cls in (FactoredRMAX, FactoredEpsilonGreedy):
    ALGORITHMS[_cls.__name__] = (_cls, {"task_selection": "random"})
    ALGORITHMS[f"{_cls.__name__}_flat"] = (_cls, {})
ENUMERATE_UP_TO = 20_000  # observation spaces up to this many vectors are tried whole


def entries(only_ours: bool = False, slow_when: str | None = None) -> list:
    """The registry's entries as test parameters (``only_ours``: the ``CSRL/`` ids, whose
    classes are ours; ``slow_when``: an entry whose field of that name is set runs under ``-m slow``)."""
    return [
        pytest.param(e, id=e.label, marks=[pytest.mark.slow] if slow_when and getattr(e, slow_when) else [])
        for e in BUNDLED_ENVS
        if e.registered_here or not only_ours
    ]


def states_to_try(entry: BundledEnv, space: gym.spaces.MultiDiscrete) -> np.ndarray:
    """Every vector of a small observation space; of a large one 300 seeded samples and the
    entry's goal states (a batched ``predict`` selects a task per state by simulation: about
    1.5 ms a household state)."""
    nvec = space.nvec.astype(np.int64)
    if int(np.prod(nvec)) <= ENUMERATE_UP_TO:
        return np.stack(np.unravel_index(np.arange(int(np.prod(nvec))), nvec), axis=1)
    samples = np.random.default_rng(0).integers(0, nvec, size=(300, len(nvec)))
    goals = np.asarray(entry.goal_states, dtype=np.int64).reshape(-1, len(nvec))
    assert len(goals), f"{entry.id}: a large observation space needs goal_states in its registry entry"
    assert all(space.contains(g) for g in goals), f"{entry.id}: goal_states outside {space}"
    return np.concatenate([samples, goals])


# -- registration, metadata -------------------------------------------------------------------


def test_ids_cards_and_labels_are_unique():
    for attribute in ("id", "card", "label"):
        values = [getattr(e, attribute) for e in BUNDLED_ENVS]
        assert len(set(values)) == len(values), attribute


@pytest.mark.parametrize("entry", entries())
def test_registered_as_the_entry_says(entry):
    spec = gym.registry[entry.id]
    assert spec.max_episode_steps == entry.max_episode_steps
    if entry.registered_here:
        cls = entry.env_class
        assert spec.entry_point == (entry.entry_point or f"{cls.__module__}:{cls.__qualname__}")
        assert isinstance(entry.make().unwrapped, cls)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        importlib.reload(csrl_envs)  # re-importing does not register again (gymnasium would warn)


# Taxi's DBN (csrl_envs.taxi.taxi_dbn) gives the passenger the destination as a parent under
# dropoff, which gymnasium's dynamics do not need: a dropoff at the destination sets the
# passenger to the landmark the taxi is at, as at any other landmark (the destination decides
# the reward and the termination only). A superset, which Factored R-MAX learns more slowly with.
NOT_A_PARENT = {("Taxi-v4", "passenger", "dropoff"): {"destination"}}


@pytest.mark.parametrize("entry", entries())
def test_theorem_1_parents_hold_the_true_dbn_parents(entry):
    """Under every action, the parents Theorem 1 derives from the hierarchy for each component
    hold the env's true DBN parents of its features: CSRL's factored model can express the
    env's dynamics (a hierarchy that leaves a true parent out plans with a wrong model)."""
    env = entry.make()
    h, dbn = find_hierarchy(env), env.metadata[DBN_METADATA_KEY]
    names = h.feature_names
    for comp in h.components:
        for a, action in enumerate(h.actions):
            parents = {names[i] for i in h.parent(comp.index, a)}
            for f in comp.features:
                true = set(dbn[action].get(names[f], [names[f]]))  # a feature left out depends on itself
                true -= NOT_A_PARENT.get((entry.id, names[f], action), set())
                assert true <= parents, (entry.id, names[f], action, sorted(parents))


@pytest.mark.parametrize("entry", entries())
def test_carries_a_hierarchy_that_fits_its_spaces_its_dbn_and_a_maxq_hierarchy(entry):
    env = entry.make()
    hierarchy = find_hierarchy(env)
    assert hierarchy is not None
    hierarchy.check_observation_space(env.observation_space)
    hierarchy.check_action_space(env.action_space)
    assert env.metadata[DBN_METADATA_KEY] == hierarchy.with_dbn(env.metadata[DBN_METADATA_KEY]).dbn
    maxq_env = entry.make(maxq=True)
    maxq = maxq_env.metadata.get(MAXQ_METADATA_KEY)
    assert maxq is not None
    if entry.env_class is csrl_envs.HouseholdEnv:  # a function saying why MAXQ cannot express it
        with pytest.raises(HierarchyError, match="MAXQ cannot express"):
            maxq()
        return
    maxq = maxq() if callable(maxq) else maxq
    maxq.check_observation_space(maxq_env.observation_space)
    maxq.check_action_space(maxq_env.action_space)


# -- check_env and the render modes -----------------------------------------------------------


@pytest.mark.parametrize("entry", entries())
def test_check_env_in_every_render_mode(entry, capsys):
    """For our envs the registered spec lets ``check_env`` re-make the env in every mode;
    a gymnasium env is checked through the wrapper that gives it its hierarchy."""
    env = entry.make(render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        if entry.registered_here:
            check_env(env.unwrapped, skip_render_check=False)
            assert capsys.readouterr().out  # the "human" one printed its text picture
        else:
            warnings.filterwarnings("ignore", message=".*is different from the unwrapped version")  # our wrapper is what is checked
            check_env(env, skip_render_check=True)
            env.reset(seed=0)
            assert env.render().ndim == 3
    env.close()


@pytest.mark.parametrize("entry", entries(only_ours=True))
def test_declares_the_three_render_modes_and_refuses_others(entry):
    cls = entry.env_class
    assert cls.metadata["render_modes"] == MODES and cls.metadata["render_fps"] == 4
    assert entry.make().metadata["render_modes"] == MODES  # also through the wrappers
    for mode in MODES:
        assert entry.make(render_mode=mode).render_mode == mode
    message = r"render_mode must be one of \['ansi', 'rgb_array', 'human'\] or None, got "
    for bad in ("rgb_array_list", "Human", 3):
        with pytest.raises(ValueError, match=message + re.escape(repr(bad))):
            cls(render_mode=bad, **entry.kwargs)
    # through gym.make too ("rgb_array_list" gym.make itself turns into a RenderCollection
    # where the class is the entry point; a non-string it fails on before the env is made)
    with pytest.raises(ValueError, match=message + "'Human'"), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gymnasium's own warning of the unknown mode comes first
        entry.make(render_mode="Human")


@pytest.mark.parametrize("entry", entries(only_ours=True))
def test_rgb_array_is_a_picture_of_the_state(entry):
    """A frame of one shape after reset and every step, the caller's own copy, the same for the
    same state; some action from the start changes it."""
    env = entry.make(render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    assert isinstance(first, np.ndarray) and first.dtype == np.uint8 and first.ndim == 3 and first.shape[2] == 3
    first[:] = 0
    assert env.render().any()
    np.testing.assert_array_equal(env.render(), env.render())
    changed = False
    for action in range(env.action_space.n):
        env.reset(seed=0)
        before = env.render()
        env.step(action)
        after = env.render()
        assert after.shape == before.shape
        changed |= not np.array_equal(before, after)
    assert changed, "no action from the start changes the picture"


@pytest.mark.parametrize("entry", entries(only_ours=True))
def test_render_without_a_mode_warns_and_returns_none(entry):
    env = entry.make()
    env.reset(seed=0)
    with pytest.warns(UserWarning):
        assert env.render() is None


@pytest.mark.parametrize("entry", entries(only_ours=True))
def test_human_prints_the_ansi_picture(entry, capsys):
    human, ansi = entry.make(render_mode="human"), entry.make(render_mode="ansi")
    for env in (human, ansi):
        env.reset(seed=3)
        env.action_space.seed(3)
    capsys.readouterr()
    for _ in range(4):
        assert human.render() is None
        text = ansi.render()
        assert isinstance(text, str) and capsys.readouterr().out == text
        action = human.action_space.sample()
        assert ansi.action_space.sample() == action
        human.step(action)
        ansi.step(action)


# -- the exact optimum ------------------------------------------------------------------------


@pytest.mark.parametrize("entry", entries(slow_when="slow_exact"))
def test_the_exact_optimum_is_reproduced(entry):
    """``exact_optimum`` gives the number the tables show, to the decimals they show it."""
    decimals = len(repr(entry.optimum).partition(".")[2])
    computed = entry.exact_optimum(entry.make().unwrapped)
    assert computed == pytest.approx(entry.optimum, abs=0.5 * 10.0**-decimals), entry.id


# -- every algorithm's predict, on every state ------------------------------------------------


@pytest.mark.parametrize("name", ALGORITHMS)
@pytest.mark.parametrize("entry", entries(slow_when="slow_predict"))
def test_predict_is_total_on_every_state(entry, name):
    """``predict`` returns an action from the action space for every state (goal and terminal
    ones too), before learning and after some, for both policies: SB3's contract."""
    cls, settings = ALGORITHMS[name]
    env = entry.make(maxq=cls is RMAXQ)
    if cls is RMAXQ and entry.env_class is csrl_envs.HouseholdEnv:
        with pytest.raises(HierarchyError, match="MAXQ cannot express"):
            cls(env, seed=0)
        return
    if name.endswith("_flat") and int(np.prod(env.observation_space.nvec)) > ENUMERATE_UP_TO:
        pytest.skip("flat planning is over the joint space: only on the small envs")
    if cls.__name__ in entry.too_large_for:
        pytest.skip(f"{cls.__name__}'s models of {entry.id} do not fit this machine (the entry's too_large_for)")
    model = cls(env, seed=0, **settings)
    states = states_to_try(entry, env.observation_space)
    for steps in (0, 300):
        model.learn(steps) if steps else None
        for deterministic in (False, True):
            actions, state = model.predict(states, deterministic=deterministic)
            assert state is None and actions.shape == (len(states),)
            assert actions.min() >= 0 and actions.max() < env.action_space.n, (steps, deterministic)


# -- CSRL learns the optimum ------------------------------------------------------------------


def card_shortfall(entry: BundledEnv) -> float | None:
    """The shortfall the entry's card shows under a slow snippet that is this test's run (CSRL
    with its defaults, seed 0, ``learn_steps`` steps on ``gym.make(entry.id)``, scored by the
    entry's ``optimality_gap``), or ``None``. ``test_docs`` checks that the snippet prints
    exactly what the card shows, so such a run is trained once, there."""
    gap = entry.optimality_gap
    for block in python_blocks(ROOT / "docs" / "environments" / f"{entry.card}.md"):
        if block.slow and block.output is not None and all(part in block.code for part in (
            f'gym.make("{entry.id}")', f"CSRL(env, seed=0).learn({entry.learn_steps:_})",
            f"from {gap.__module__} import {gap.__name__}", f"{gap.__name__}(model, env)",
        )):
            return float(block.output.split()[-1])
    return None


@pytest.mark.parametrize("entry", entries(slow_when="slow"))
def test_csrl_learns_the_optimum(entry):
    """With its defaults (seed 0) after the entry's ``learn_steps``: the deployment policy's
    shortfall from the optimum over the start states (exact where the dynamics allow)."""
    shown = card_shortfall(entry)
    if shown is not None:  # the card's run (DoorKey-8x8, UnlockPickup: minutes each)
        assert shown <= entry.gap_tolerance
        return
    model = trained_csrl(entry.id, entry.learn_steps)  # shared with the tests that query the same run
    assert entry.optimality_gap(model, entry.make()) <= entry.gap_tolerance


def test_a_card_run_is_recognized_only_as_this_tests_run():
    """:func:`card_shortfall` finds DoorKey-8x8's and UnlockPickup's runs, and no run of
    other steps or another env."""
    for name in ("CSRL/MiniGrid-DoorKey-8x8-v0", "CSRL/MiniGrid-UnlockPickup-v0"):
        entry = next(e for e in BUNDLED_ENVS if e.id == name)
        assert card_shortfall(entry) is not None
        for changed in ({"learn_steps": entry.learn_steps + 1}, {"id": entry.id.replace("-v0", "-v1")}):
            assert card_shortfall(dataclasses.replace(entry, **changed)) is None


# -- the cards and the tables -----------------------------------------------------------------


@pytest.mark.parametrize("entry", entries())
def test_the_card_is_there_and_wired_into_the_docs(entry):
    page = ROOT / "docs" / "environments" / f"{entry.card}.md"
    assert page.exists(), f"{entry.id}: its card docs/environments/{entry.card}.md is missing"
    text = page.read_text()
    assert text.startswith(f"# {entry.id}"), f"{page.name} must be titled with the id"
    if entry.env_class is not None and f"../_generated/{entry.env_class.__name__}.md" in text:
        card = entry.env_class.__doc__
    else:
        card = text  # the card is the page alone
    for section in ("## Description", "## Action Space", "## Observation Space", "## Rewards", "## Starting State", "## Episode End"):
        assert section in card, f"{entry.id}: its card lacks {section!r}"


def test_the_docs_build_lists_every_card_and_removes_leftovers(tmp_path, monkeypatch):
    conf = _docs_conf(monkeypatch)
    (tmp_path / "Gone.md").write_text("a card whose env left the registry")
    conf.write_generated(tmp_path)
    written = {p.name for p in tmp_path.iterdir()}
    assert "Gone.md" not in written
    assert written == {"environments.md", *(f"{e.env_class.__name__}.md" for e in BUNDLED_ENVS if e.env_class)}
    index = (tmp_path / "environments.md").read_text()
    for entry in BUNDLED_ENVS:
        assert f"({entry.card}.md)" in index and f"\n{entry.card}\n" in index, entry.id


def _docs_conf(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "docs"))
    import conf

    return conf


def test_the_readme_table_is_the_registry_s():
    table = readme_table((ROOT / "README.md").read_text())
    assert table is not None, "README.md lost the markers around its table of environments"
    assert table == env_table(README_LINKS), "README.md's table is stale: run `python -m csrl_envs --write-readme`"
