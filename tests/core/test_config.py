import pytest

from packbench.config import ConfigError, EnvConfig, PrepareConfig, config_hash, from_dict, to_dict, with_overrides
from packbench.types import Container


def test_config__round_trip_through_dict():
    cfg = PrepareConfig(container=Container(0.4, 0.3, 0.2), n_points=128)
    assert from_dict(PrepareConfig, to_dict(cfg)) == cfg


def test_config__overrides_change_only_named_fields_and_hash():
    cfg = PrepareConfig()
    new = with_overrides(cfg, {"dedup": {"c": 0.3}})
    assert new.dedup.c == 0.3 and new.stable == cfg.stable
    assert config_hash(new) != config_hash(cfg)
    assert config_hash(with_overrides(cfg, {})) == config_hash(cfg)


def test_config__unknown_key_is_an_error_naming_it():
    with pytest.raises(ConfigError, match="dedup: unknown key.*pitch"):
        from_dict(PrepareConfig, {"dedup": {"pitch": 1}})


def test_config__type_errors_are_reported():
    with pytest.raises(ConfigError, match="n_candidates"):
        from_dict(EnvConfig, {"n_candidates": "many"})
    assert from_dict(EnvConfig, {"dh": 1}).dh == 1.0


def test_config__floats_accept_yaml_exponents_and_optionals():
    # YAML 1.1 reads "5e-5" (no dot) as a string: `--set lr=5e-5` must still give a float
    from packbench.cli_util import parse_sets
    from packbench.learned.train import TrainConfig

    cfg = TrainConfig.from_dict({"dataset": "blockout", **parse_sets(["lr=5e-5", "hours=2"])})
    assert cfg.lr == 5e-5 and isinstance(cfg.lr, float)
    assert cfg.hours == 2.0 and isinstance(cfg.hours, float)
    assert TrainConfig.from_dict({"dataset": "blockout", "hours": None}).hours is None
    for bad in ({"lr": "fast"}, {"lr": True}, {"hours": "soon"}):
        with pytest.raises(ConfigError, match="expected a number"):
            TrainConfig.from_dict({"dataset": "blockout", **bad})


@pytest.mark.parametrize("override, needle", [
    ({"dedup": {"c": -1}}, "DedupConfig.c"), ({"n_points": 0}, "PrepareConfig.n_points"),
    ({"watertight": {"backend": "marching"}}, "WatertightConfig.backend"),
    ({"verify": {"time_step_s": 0}}, "VerifyConfig.time_step_s"),
    ({"stable": {"min_probability": 2}}, "StableConfig.min_probability"),
    ({"blockout": {"cell_m": 0}}, "BlockoutConfig.cell_m"),
])
def test_prepare_config__impossible_values_are_refused_where_they_enter(override, needle):
    from packbench.config import ConfigError, PrepareConfig, with_overrides

    with pytest.raises(ConfigError, match=needle):
        with_overrides(PrepareConfig(), override)
