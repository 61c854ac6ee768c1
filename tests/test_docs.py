"""The documentation cannot drift from the code: its parameter tables are generated from the
config dataclasses (``docs/params.py``), every parameter appears in a table, command-line
defaults equal the dataclass defaults the tables show, and relative links resolve."""

import dataclasses
import importlib.util
import re
import sys
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"


@pytest.fixture(scope="module")
def params():
    pytest.importorskip("torch")  # NetConfig and RainbowConfig live beside torch code
    spec = importlib.util.spec_from_file_location("docs_params", DOCS / "params.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["docs_params"] = module
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop("docs_params", None)


def _all_fields(params):
    """``Class.field`` of every documented config field, nested groups flattened."""
    out = set()
    for g in params.groups().values():
        for f in dataclasses.fields(g.cls):
            if not params._nested(g.cls, f):
                out.add(f"{g.cls.__name__}.{f.name}")
    return out


def test_docs__every_config_field_is_in_a_parameter_block(params):
    assert params.missing() == []


def test_docs__generated_tables_match_the_dataclasses(params):
    stale = params.stale()
    assert stale == [], f"out of date: {stale}; run `python docs/params.py --write`"


def test_docs__every_config_dataclass_is_documented(params):
    from packbench import config

    documented = {g.cls for g in params.groups().values()}
    ours = {obj for obj in vars(config).values()
            if isinstance(obj, type) and dataclasses.is_dataclass(obj) and obj.__module__ == config.__name__}
    assert ours - documented == set()


def test_docs__a_new_field_fails_the_check(params, monkeypatch):
    from packbench.config import DedupConfig

    fields = DedupConfig.__dataclass_fields__
    extra = dataclasses.field(default=1.0)
    extra.name, extra._field_type = "new_knob", dataclasses._FIELD
    monkeypatch.setitem(fields, "new_knob", extra)
    monkeypatch.setitem(DedupConfig.__annotations__, "new_knob", "float")
    monkeypatch.setitem(params.UNITS, "DedupConfig.new_knob", "m")
    monkeypatch.setitem(params.MEANINGS, "DedupConfig.new_knob", "A knob added after the docs were written.")
    assert "DedupConfig.new_knob" in _all_fields(params)
    assert "docs/method/data-preparation.md" in params.stale()


def test_docs__a_changed_default_fails_the_check(params, monkeypatch):
    from packbench.config import EnvConfig

    monkeypatch.setattr(EnvConfig.__dataclass_fields__["dg"], "default", 3)
    assert {"docs/method/candidates.md", "docs/parameters.md"} <= set(params.stale())


def test_docs__every_field_has_a_unit_and_a_meaning(params):
    for gid in params.groups():
        for row in params.rows(gid):  # raises naming the field when either is missing
            assert row.unit and row.meaning.endswith((".", ")")), (gid, row.field, row.meaning)


def _click_defaults(command):
    """Explicit defaults of a command's options (unset ones, e.g. click's UNSET sentinel, left out)."""
    return {p.name: p.default for p in command.params
            if p.default is not None and isinstance(p.default, (bool, int, float, str))}


@pytest.mark.parametrize("command, group", [("eval_cmd", "eval"), ("tune", "tune"), ("train", "train")])
def test_docs__command_line_defaults_equal_the_dataclass_defaults(params, command, group):
    """A flag's default must be the field's default that the tables show."""
    from packbench import cli

    g = params.groups()[group]
    defaults = _click_defaults(getattr(cli, command))
    fields = {f.name: f for f in dataclasses.fields(g.cls)}
    flag_to_param = {"--method": "methods", "-n": "n", "--episode-timeout": "episode_timeout",
                     "--ray-address": "ray_address", "--init-from": "init_from", "--sim-mode": "sim_mode"}
    checked = 0
    for name, flag in g.flags.items():
        if not flag.startswith("-"):
            continue
        param = flag_to_param.get(flag, flag.lstrip("-").replace("-", "_"))
        if param not in defaults or name not in fields:
            continue
        f = fields[name]
        want = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        assert defaults[param] == want, \
            f"{command} {flag}: CLI default {defaults[param]!r}, {g.cls.__name__}.{name} {want!r}"
        checked += 1
    assert checked >= 3


def _headings(params, text):
    return {anchor for _, anchor in params.headings(text)}


def test_docs__relative_links_resolve(params):
    pages = sorted(DOCS.rglob("*.md"))
    assert len(pages) >= 12
    bad = []
    for page in pages:
        for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
            if re.match(r"[a-z]+://", target):
                continue
            path, _, anchor = target.partition("#")
            dest = (page.parent / path).resolve() if path else page
            if not dest.exists():
                bad.append(f"{page.name}: {target} (no file)")
            elif anchor and anchor not in _headings(params, dest.read_text()):
                bad.append(f"{page.name}: {target} (no heading)")
    assert bad == []


def test_docs__the_parser_splits_shared_docstring_entries(params):
    """Entries naming several fields share their text; ``; name:`` inside an entry starts a field."""

    @dataclasses.dataclass
    class Cfg:
        """Doc.

        Attributes:
            a / b: shared text.
            c: own text; d: text of d.
            e: spans
                two lines.
        """

        a: int = 0
        b: int = 0
        c: int = 0
        d: int = 0
        e: int = 0

    got = params._attributes(Cfg)
    assert got == {"a": "shared text.", "b": "shared text.", "c": "own text.", "d": "text of d.",
                   "e": "spans two lines."}
