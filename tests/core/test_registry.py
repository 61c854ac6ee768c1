import pytest

from packbench.registry import Registry, RegistryError, parse_id


def test_registry__bare_name_resolves_highest_version():
    r = Registry("thing")
    r.register("foo-v0", lambda x=1: ("v0", x))
    r.register("foo-v2", lambda x=1: ("v2", x))
    assert r.make("foo") == ("v2", 1)
    assert r.make("foo-v0", x=5) == ("v0", 5)


def test_registry__refuses_duplicates_and_unversioned():
    r = Registry("thing")
    r.register("foo-v0", dict)
    with pytest.raises(RegistryError, match="already registered"):
        r.register("foo-v0", dict)
    with pytest.raises(RegistryError, match="must carry a version"):
        r.register("bar", dict)


def test_registry__unknown_id_lists_known_ones():
    r = Registry("method")
    r.register("blbf-v0", dict)
    with pytest.raises(RegistryError, match=r"unknown method 'nope'.*blbf-v0"):
        r.spec("nope")


def test_registry__string_entry_point_is_imported_lazily():
    r = Registry("thing")
    r.register("od-v0", "collections:OrderedDict")
    assert type(r.make("od")).__name__ == "OrderedDict"


def test_parse_id__splits_version():
    assert parse_id("random-candidate-v3") == ("random-candidate", 3)
    assert parse_id("blbf") == ("blbf", None)


def test_builtin_registries__list_recipes_and_generators():
    from packbench.registry import datasets, generators

    assert {"blockout", "general", "kitchen", "abc"} <= set(datasets.names())
    assert {"uniform", "category", "from-file"} <= set(generators.names())
