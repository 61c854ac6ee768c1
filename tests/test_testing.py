"""The plugin author's kit: every registered method and recipe passes the checks users run."""

import pytest

from packbench.registry import datasets, methods
from packbench.testing import check_env, check_method


@pytest.mark.parametrize("method_id", [s.id for s in methods])
def test_check_method__every_registered_method_keeps_the_contract(blockout_dataset, method_id, tmp_path):
    space = methods.spec(method_id).kwargs.get("action_space")
    if space is None:
        check_method(methods.make(method_id, dataset=blockout_dataset), blockout_dataset, n_sequences=1)
        return
    # an action-space ablation ships no weights: an untrained network of its space has the same contract
    pytest.importorskip("torch")
    from packbench.env.factory import env_config_for
    from packbench.learned.checkpoint import save_checkpoint
    from packbench.learned.networks import CandidateQNet, NetConfig
    from packbench.learned.policy import policy_config

    env = env_config_for(blockout_dataset, {"action_space": space})
    net_cfg = NetConfig(container=env.container, dh=env.dh, n_points=env.n_points, n_candidates=env.n_candidates)
    save_checkpoint(tmp_path / "p", CandidateQNet(net_cfg), policy_config(env, net_cfg))
    method = methods.make(method_id, dataset=blockout_dataset, checkpoint=str(tmp_path / "p"), env_config=env)
    check_method(method, blockout_dataset, n_sequences=1, env={"action_space": space})


def test_check_method__refuses_a_method_that_cannot_act_in_the_action_space(blockout_dataset):
    with pytest.raises(ValueError, match="scans the resolution-complete set itself"):
        check_method(methods.make("blbf", dataset=blockout_dataset), blockout_dataset, n_sequences=1,
                     env={"action_space": "inline"})


def test_check_method__names_a_method_that_picks_a_masked_row(blockout_dataset):
    import numpy as np

    class Bad:
        name, action_set = "bad", "candidates"

        def reset(self, seed=None):
            pass

        def select(self, obs):
            return 0, int(np.flatnonzero(~obs.candidates.mask)[0])

    with pytest.raises(AssertionError, match="not a valid candidate"):
        check_method(Bad(), blockout_dataset, n_sequences=1)


def test_check_method__names_a_method_that_is_not_deterministic(blockout_dataset):
    import numpy as np

    class Drifting:
        name, action_set = "drifting", "candidates"
        calls = 0

        def reset(self, seed=None):
            pass

        def select(self, obs):
            Drifting.calls += 1
            valid = np.flatnonzero(obs.candidates.mask)
            return 0, int(valid[Drifting.calls % len(valid)])

    with pytest.raises(AssertionError, match="not deterministic"):
        check_method(Drifting(), blockout_dataset, n_sequences=1)


def test_check_env__passes_on_blockout_with_and_without_a_buffer(blockout_dataset):
    check_env(blockout_dataset)
    check_env(blockout_dataset, buffer=3)


@pytest.mark.parametrize("recipe_id", [s.id for s in datasets])
def test_every_registered_recipe__describes_its_sources_and_builds_a_valid_config(recipe_id):
    recipe = datasets.make(recipe_id)
    cfg = recipe.prepare_config()
    assert recipe.id == recipe_id and cfg.n_points >= 1 and recipe.description
