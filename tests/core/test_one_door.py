"""One door per parameter: every mode is a Literal checked where its config is built, and no
setting is reachable under a second path (EvalConfig, TrainConfig, TuneConfig, PackingEnv)."""

from __future__ import annotations

import dataclasses
import json
import typing

import pytest

import packbench.bench.experiments as experiments
import packbench.bench.runner as runner
import packbench.bench.tune as tune
import packbench.config as c
import packbench.learned.config as learned_config
from packbench.config import ConfigError, RangeChecked, from_dict, literal_choices

#: every config dataclass with a mode string
MODE_CONFIGS = [c.DecomposeConfig, c.WatertightConfig, c.ScaleConfig, c.CutConfig, c.SimConfig, c.ShapeSplitConfig,
                c.EnvConfig,
                learned_config.TrainConfig, tune.TuneConfig, runner.EvalConfig, experiments.ExperimentConfig]


def _modes(cls) -> list[str]:
    return sorted(literal_choices(cls))


@pytest.mark.parametrize("cls", MODE_CONFIGS, ids=lambda cls: cls.__name__)
def test_modes__are_literals_refused_on_construction_and_from_a_dict_with_the_same_error(cls):
    assert issubclass(cls, RangeChecked)
    required = {"name": "noise"} if cls is experiments.ExperimentConfig else {}
    for name in _modes(cls):
        with pytest.raises(ConfigError, match=f"{cls.__name__}.{name}: 'bogus' is not one of"):
            cls(**required, **{name: "bogus"})
        with pytest.raises(ConfigError, match=f"{cls.__name__}.{name}: 'bogus' is not one of"):
            from_dict(cls, {**required, name: "bogus"})
        for good in literal_choices(cls)[name]:
            try:
                assert getattr(cls(**required, **{name: good}), name) == good
            except ConfigError as exc:  # a rule across fields (rays=bullet needs ray_radius_m=0), not the mode's
                assert "is not one of" not in str(exc)


def test_modes__every_mode_field_is_a_literal():
    expected = {c.DecomposeConfig: ["preprocess", "preset"], c.WatertightConfig: ["backend"], c.ScaleConfig: ["mode"],
                c.CutConfig: ["arrival", "mode"], c.SimConfig: ["heightmap", "mode", "rays"],
                c.ShapeSplitConfig: ["subset"], c.EnvConfig: ["action_space", "fallout", "object_maps"],
                learned_config.TrainConfig: ["backend", "env_kind", "eval_sim_mode"], tune.TuneConfig: [],
                runner.EvalConfig: ["backend"], experiments.ExperimentConfig: ["sim_mode"]}
    assert {cls: _modes(cls) for cls in MODE_CONFIGS} == expected


def test_modes__every_packbench_dataclass_with_a_literal_checks_it_on_construction():
    import importlib
    import inspect
    import pkgutil

    import packbench

    unchecked = []
    for info in pkgutil.walk_packages(packbench.__path__, "packbench."):
        if info.name.endswith("__main__"):
            continue
        mod = importlib.import_module(info.name)
        for obj in vars(mod).values():
            if inspect.isclass(obj) and dataclasses.is_dataclass(obj) and obj.__module__ == mod.__name__:
                try:
                    modes = literal_choices(obj)
                except NameError:  # annotations naming types the module imports only for checkers
                    continue
                if modes and not issubclass(obj, RangeChecked):
                    unchecked.append(f"{obj.__module__}.{obj.__name__}")
    assert unchecked == []


def test_sim_modes__one_list_used_by_every_command():
    from click.testing import CliRunner

    from packbench.cli import main

    assert c.SIM_MODES == typing.get_args(c.SimMode) == ("full", "partial", "kinematic")
    for cmd in ("eval", "train", "tune", "experiment"):
        out = CliRunner().invoke(main, [cmd, "--help"]).output
        assert "[full|partial|kinematic]" in out, cmd


# --------------------------------------------------------------------------- train
def test_train_config__the_training_physics_is_env_sim_mode_default_partial():
    TrainConfig = learned_config.TrainConfig
    assert TrainConfig().env == {"sim": {"mode": "partial"}} and TrainConfig().sim_mode == "partial"
    cfg = TrainConfig(env={"dg": 1, "sim": {"mode": "kinematic"}})
    assert cfg.sim_mode == "kinematic" and cfg.env["dg"] == 1
    with pytest.raises(TypeError):
        TrainConfig(sim_mode="full")  # not a field any more: one door


def test_train_config__an_older_record_with_sim_mode_reads_as_env_sim_mode():
    TrainConfig = learned_config.TrainConfig
    old = {"dataset": "blockout", "sim_mode": "kinematic", "env": {"dg": 1}}
    cfg = TrainConfig.from_dict(old)
    assert cfg.env == {"dg": 1, "sim": {"mode": "kinematic"}}
    assert "sim_mode" in old  # the caller's dict is not modified
    with pytest.raises(ConfigError, match="sim_mode 'kinematic' contradicts env.sim.mode 'full'"):
        TrainConfig.from_dict({"sim_mode": "kinematic", "env": {"sim": {"mode": "full"}}})


@pytest.mark.parametrize("group, key, door", [
    ("net", "dh", "env.dh"), ("net", "n_candidates", "env.n_candidates"), ("net", "n_points", "env.n_points"),
    ("net", "container", "env.container"), ("net", "seed", "seed"),
    ("order_net", "buffer_size", "env.buffer_size"), ("order_net", "dh", "env.dh"), ("order_net", "atoms", "net.atoms"),
])
def test_train_config__network_settings_the_environment_fixes_are_refused(group, key, door):
    env = {"buffer_size": 2} if group == "order_net" else {}
    with pytest.raises(ConfigError, match=f"TrainConfig.{group}.{key}: the network takes it from {door}"):
        learned_config.TrainConfig(env=env, **{group: {key: 1}})


def test_train_config__bad_groups_and_env_values_are_refused_before_any_work():
    TrainConfig = learned_config.TrainConfig
    for kw, needle in ((dict(env=3), "TrainConfig.env: expected a mapping"),
                       (dict(env={"sim": "full"}), "TrainConfig.env.sim: expected a group"),
                       (dict(net=[1]), "TrainConfig.net: expected a mapping"),
                       (dict(env={"sim": {"mode": "fast"}}), "SimConfig.mode: 'fast' is not one of"),
                       (dict(env={"dgg": 1}), "TrainConfig.env: unknown key")):
        with pytest.raises(ConfigError, match=needle):
            TrainConfig(**kw)


def test_load_run_config__an_older_run_folder_resumes_and_a_repeated_set_agrees(tmp_path):
    from packbench.config import to_dict
    from packbench.learned.train import load_run_config

    rec = to_dict(learned_config.TrainConfig(dataset="blockout", env={"dg": 1}))
    rec["env"]["sim"].pop("mode")
    rec["sim_mode"] = "kinematic"  # the layout before the physics moved to env.sim.mode
    (tmp_path / "config.json").write_text(json.dumps(rec))
    cfg = load_run_config(tmp_path, hours=2.0, env={"dg": 1}, seed=0)
    assert cfg.env == {"dg": 1, "sim": {"mode": "kinematic"}} and cfg.hours == 2.0 and cfg.resume
    assert load_run_config(tmp_path, env={"sim": {"mode": "kinematic"}}).sim_mode == "kinematic"
    with pytest.raises(ConfigError, match="cannot change env.sim.mode"):
        load_run_config(tmp_path, env={"sim": {"mode": "full"}})
    with pytest.raises(ConfigError, match="cannot change env.dg"):
        load_run_config(tmp_path, env={"dg": 2})
    assert load_run_config(tmp_path, sim_mode="kinematic").sim_mode == "kinematic"  # the old spelling, same value
    with pytest.raises(ConfigError, match="cannot change env.sim.mode"):
        load_run_config(tmp_path, sim_mode="full")


# --------------------------------------------------------------------------- tune, eval, env
def test_tune_config__the_physics_is_env_sim_mode_default_kinematic():
    assert tune.TuneConfig().env == {"sim": {"mode": "kinematic"}}
    cfg = tune.TuneConfig(env={"sim": {"mode": "full"}, "dg": 1})
    assert cfg.sim_mode == "full" and cfg.env["dg"] == 1
    with pytest.raises(TypeError):
        tune.TuneConfig(sim_mode="full")
    with pytest.raises(ConfigError, match="SimConfig.mode: 'fast' is not one of"):
        tune.TuneConfig(env={"sim": {"mode": "fast"}})


def test_tune_state_key__keeps_the_layout_before_the_mode_moved_so_an_interrupted_tuning_resumes():
    from packbench.config import config_hash

    base = dict(dataset="blockout", population=20, iterations=10, episodes=12, elite=0.25, noise=0.1, init_std=1.0,
                seed=0, workers=2)
    assert config_hash(tune._keyed(tune.TuneConfig())) == config_hash({**base, "sim_mode": "kinematic", "env": {}})
    cfg = tune.TuneConfig(env={"dg": 1, "sim": {"mode": "full", "solver_iterations": 30}})
    assert tune._keyed(cfg)["env"] == {"dg": 1, "sim": {"solver_iterations": 30}}
    assert tune._keyed(cfg)["sim_mode"] == "full" and cfg.env["sim"]["mode"] == "full"  # cfg left as it is


def test_eval_config__k_has_one_field_and_env_buffer_size_moves_into_it():
    EvalConfig, run_hash = runner.EvalConfig, runner.run_hash
    moved = EvalConfig(methods=("ff",), env={"buffer_size": 3, "dg": 1})
    assert moved.buffer == 3 and moved.env == {"dg": 1}
    assert run_hash(moved) == run_hash(EvalConfig(methods=("ff",), buffer=3, env={"dg": 1}))
    assert EvalConfig(methods=("ff",)).buffer == 1
    assert EvalConfig(methods=("ff",), buffer=3, env={"buffer_size": 3}).buffer == 3
    with pytest.raises(ConfigError, match="env.buffer_size 3 contradicts buffer 2"):
        EvalConfig(methods=("ff",), buffer=2, env={"buffer_size": 3})
    with pytest.raises(ConfigError, match="EvalConfig.order: 'bogus' is not one of joint, lfss, random"):
        EvalConfig(methods=("ff",), order="bogus")


def test_packing_env__keyword_overrides_apply_on_top_of_a_given_config(blockout_dataset):
    from packbench.env.factory import env_config_for
    from packbench.env.packing_env import PackingEnv

    base = env_config_for(blockout_dataset, {"sim": {"mode": "kinematic"}})
    env = PackingEnv(blockout_dataset, config=base, buffer_size=3, sim={"solver_iterations": 30})
    try:
        assert env.config.buffer_size == 3 and env.config.sim.solver_iterations == 30
        assert env.config.sim.mode == "kinematic" and env.config.dtheta == base.dtheta
    finally:
        env.close()
