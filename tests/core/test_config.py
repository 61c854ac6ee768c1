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
