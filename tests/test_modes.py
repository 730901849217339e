"""Every task-selection mode of ``sb3_csrl.smdp.SELECTION_MODES``, through the whole SB3 life
cycle: learn, predict (a pure query, both policies), save, load, continue exactly. A new mode
is one table entry; this test then covers it."""

from __future__ import annotations

import inspect
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import sb3_csrl  # noqa: F401  (registers the environments)
from conftest import assert_same_state, learned_state
from sb3_csrl import CSRL, FactoredRMAX
from sb3_csrl.execution import TASK_SELECTIONS, CSRLCore
from sb3_csrl.smdp import SELECTION_MODES

ENV_ID = "CSRL/PickupPlace-v0"
SETTINGS = {"fixed_order": {"task_order": ["get", "put"]}}  # what a mode needs besides its name


@pytest.mark.parametrize("mode", list(SELECTION_MODES))
def test_every_mode_learns_predicts_purely_saves_loads_and_continues(mode, tmp_path):
    model = CSRL(ENV_ID, task_selection=mode, seed=0, **SETTINGS.get(mode, {})).learn(1_500)
    exact = gym.make(ENV_ID).unwrapped.exact_model()
    states = exact.features(np.arange(0, exact.n_states, 7))
    before = learned_state(model), model.rng.bit_generator.state
    for deterministic in (True, False):
        actions = model.predict(states, deterministic=deterministic)[0]
        assert actions.shape == (len(states),) and np.isin(actions, np.arange(6)).all()
    assert_same_state(learned_state(model), before[0])  # predict is a pure query
    assert model.rng.bit_generator.state == before[1]
    model.save(tmp_path / "m.zip")
    loaded = CSRL.load(tmp_path / "m.zip", env=gym.make(ENV_ID))
    np.testing.assert_array_equal(loaded.predict(states, deterministic=True)[0], model.predict(states, deterministic=True)[0])
    np.testing.assert_array_equal(loaded.predict(states)[0], model.predict(states)[0])
    twin = CSRL.load(tmp_path / "m.zip", env=gym.make(ENV_ID))
    for m in (loaded, twin):
        m.learn(500, reset_num_timesteps=False)
    assert_same_state(learned_state(loaded), learned_state(twin))  # continuing is reproducible


def test_the_mode_table_is_what_every_algorithm_and_page_lists():
    assert TASK_SELECTIONS == tuple(SELECTION_MODES)
    for mode, entry in SELECTION_MODES.items():
        assert entry.deployed in SELECTION_MODES and not SELECTION_MODES[entry.deployed].draws
        assert entry.doc
    documented = {
        "CSRL": inspect.getdoc(CSRL), "FactoredRMAX": inspect.getdoc(FactoredRMAX), "CSRLCore": inspect.getdoc(CSRLCore),
        "docs/algorithm.md": (Path(__file__).parents[1] / "docs" / "algorithm.md").read_text(),
    }
    for where, text in documented.items():
        missing = [mode for mode in SELECTION_MODES if f'"{mode}"' not in text]
        assert not missing, f"{where} does not list the task-selection modes {missing}"


def test_an_unknown_mode_names_the_modes():
    with pytest.raises(ValueError, match=r"task_selection must be one of \['simulation', 'smdp_rmax', 'random', 'fixed_order', 'input_sets'\]"):
        CSRL(ENV_ID, task_selection="smdp")
