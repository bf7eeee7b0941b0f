"""Typed configs: defaults, YAML plus overrides, and an exact one-line message for each kind of mistake."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import pytest

from hel_torch.configtools import ConfigError, field_range, from_dict, load_config, parse_overrides, to_dict


@dataclass
class Model:
    lr: float = field_range(0.1, gt=0, help="learning rate")
    features: Literal["onehot", "compact"] = "onehot"


@dataclass
class Run:
    total_steps: int = field_range(1000, ge=1)
    name: str | None = None
    progress: bool = True


@dataclass
class Top:
    model: Model = field(default_factory=Model)
    run: Run = field(default_factory=Run)
    agent: Literal["surprise", "random"] = "surprise"
    seed: int = 0


@dataclass
class Tuned:
    run: Run = field(default_factory=lambda: Run(total_steps=50, progress=False))


@dataclass
class Needs:
    seed: int


def error(call, *args, **kwargs) -> str:
    with pytest.raises(ConfigError) as info:
        call(*args, **kwargs)
    message = str(info.value)
    assert "\n" not in message
    return message


@pytest.fixture
def in_tmp(tmp_path, monkeypatch):
    """Work in an empty directory, so that file names in messages are short and exact."""
    monkeypatch.chdir(tmp_path)
    return tmp_path


def write(directory, text, name="config.yaml") -> str:
    (directory / name).write_text(text)
    return name


def test_defaults():
    assert from_dict(Top, {}) == Top()
    assert load_config(Top, None) == Top(Model(0.1, "onehot"), Run(1000, None, True), "surprise", 0)


def test_empty_file_means_defaults(in_tmp):
    assert load_config(Top, write(in_tmp, "")) == Top()
    assert load_config(Top, write(in_tmp, "# nothing yet\n")) == Top()


def test_yaml_then_overrides(in_tmp):
    path = write(in_tmp, "model:\n  lr: 0.5\n  features: compact\nrun:\n  total_steps: 10\nseed: 3\n")
    cfg = load_config(Top, path, ["model.lr=2", "run.name=exp1", "run.progress=false", "agent=random"])
    assert cfg == Top(Model(2.0, "compact"), Run(10, "exp1", False), "random", 3)
    assert isinstance(cfg.model.lr, float)


def test_partial_section_keeps_its_default_factory_values():
    assert from_dict(Tuned, {"run": {"name": "x"}}) == Tuned(Run(total_steps=50, name="x", progress=False))


def test_exponent_without_dot_is_a_float():
    # PyYAML reads 1e-3 as a string; float fields still take it.
    assert load_config(Top, None, ["model.lr=1e-3"]).model.lr == 0.001
    assert from_dict(Model, {"lr": "2.5E+2"}).lr == 250.0


def test_nullable_field():
    assert from_dict(Run, {"name": None}).name is None
    assert load_config(Top, None, ["run.name=null"]).run.name is None


def test_parse_overrides():
    overrides = ["model.lr=0.5", "run.total_steps=2000", "agent=random", "run.progress=true", "run.name="]
    assert parse_overrides(overrides) == {
        "model": {"lr": 0.5},
        "run": {"total_steps": 2000, "progress": True, "name": None},
        "agent": "random",
    }
    assert parse_overrides(["model=3", "model.lr=0.5"]) == {"model": {"lr": 0.5}}
    assert parse_overrides(["model.lr=0.5", "model=3"]) == {"model": 3}
    assert parse_overrides(["run.name=a=b"]) == {"run": {"name": "a=b"}}


def test_to_dict_round_trip():
    cfg = Top(Model(0.25, "compact"), Run(7, "x", False), "random", 5)
    assert to_dict(cfg) == {
        "model": {"lr": 0.25, "features": "compact"},
        "run": {"total_steps": 7, "name": "x", "progress": False},
        "agent": "random",
        "seed": 5,
    }
    assert from_dict(Top, to_dict(cfg)) == cfg
    assert from_dict(Top, to_dict(Top())) == Top()


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"sead": 1}, "config.yaml: unknown key 'sead' (did you mean 'seed'?)"),
        ({"model": {"lrr": 1}}, "config.yaml: unknown key 'model.lrr' (did you mean 'model.lr'?)"),
        ({"model": {"zzz": 1}}, "config.yaml: unknown key 'model.zzz'"),
        ({"model": {"lr": "abc"}}, "config.yaml: model.lr must be a number, got 'abc'"),
        ({"model": {"lr": True}}, "config.yaml: model.lr must be a number, got True"),
        ({"run": {"total_steps": "many"}}, "config.yaml: run.total_steps must be an integer, got 'many'"),
        ({"run": {"total_steps": 1.5}}, "config.yaml: run.total_steps must be an integer, got 1.5"),
        ({"run": {"total_steps": True}}, "config.yaml: run.total_steps must be an integer, got True"),
        ({"run": {"progress": 1}}, "config.yaml: run.progress must be true or false, got 1"),
        ({"run": {"progress": "yes"}}, "config.yaml: run.progress must be true or false, got 'yes'"),
        ({"run": {"name": 5}}, "config.yaml: run.name must be a string or null, got 5"),
        ({"agent": "greedy"}, "config.yaml: agent must be one of 'surprise', 'random', got 'greedy'"),
        ({"model": {"features": 1}}, "config.yaml: model.features must be one of 'onehot', 'compact', got 1"),
        ({"model": {"lr": -1}}, "config.yaml: model.lr must be > 0, got -1.0"),
        ({"model": {"lr": 0}}, "config.yaml: model.lr must be > 0, got 0.0"),
        ({"run": {"total_steps": 0}}, "config.yaml: run.total_steps must be >= 1, got 0"),
        ({"model": 3}, "config.yaml: model must be a mapping, got 3"),
        ({"model": [0.1]}, "config.yaml: model must be a mapping, got [0.1]"),
    ],
)
def test_from_dict_errors(data, message):
    assert error(from_dict, Top, data, source="config.yaml") == message


def test_from_dict_top_level_not_a_mapping():
    assert error(from_dict, Top, [1, 2]) == "config: the top level must be a mapping, got [1, 2]"


def test_missing_required_key():
    assert error(from_dict, Needs, {}) == "config: missing required key 'seed'"
    assert from_dict(Needs, {"seed": 4}) == Needs(4)


def test_choices():
    @dataclass
    class Sizes:
        width: int = field_range(4, choices=[2, 4, 8])

    assert from_dict(Sizes, {"width": 8}).width == 8
    assert error(from_dict, Sizes, {"width": 3}) == "config: width must be one of 2, 4, 8, got 3"


def test_field_range_metadata():
    lr = Model.__dataclass_fields__["lr"]
    assert lr.default == 0.1
    assert lr.metadata["gt"] == 0
    assert lr.metadata["help"] == "learning rate"


@pytest.mark.parametrize("item", ["model.lr", "=3", ".lr=3", "model..lr=3", "model.=3", ""])
def test_bad_override_syntax(item):
    assert error(parse_overrides, [item]) == f"override {item!r}: expected KEY=VALUE"


def test_override_with_invalid_yaml_value():
    assert error(parse_overrides, ["run.name=[1"]).startswith("override 'run.name=[1': invalid YAML value (")


@pytest.mark.parametrize(
    ("item", "message"),
    [
        ("model.lrr=0.5", "override: unknown key 'model.lrr' (did you mean 'model.lr'?)"),
        ("modle.lr=0.5", "override: unknown key 'modle' (did you mean 'model'?)"),
        ("model.lr=abc", "override: model.lr must be a number, got 'abc'"),
        ("run.total_steps=0", "override: run.total_steps must be >= 1, got 0"),
        ("model=3", "override: model must be a mapping, got 3"),
    ],
)
def test_override_errors_blame_the_override(in_tmp, item, message):
    assert error(load_config, Top, write(in_tmp, "model:\n  lr: 0.5\n"), [item]) == message
    assert error(load_config, Top, None, [item]) == message


def test_file_errors_blame_the_file_despite_overrides(in_tmp):
    path = write(in_tmp, "model:\n  lrr: 0.5\n")
    assert error(load_config, Top, path, ["model.lr=0.2"]) == (
        "config.yaml: unknown key 'model.lrr' (did you mean 'model.lr'?)"
    )


def test_override_replaces_a_bad_file_value(in_tmp):
    path = write(in_tmp, "model:\n  lr: abc\n")
    assert load_config(Top, path, ["model.lr=0.2"]).model.lr == 0.2


def test_missing_file(in_tmp):
    assert error(load_config, Top, "x.yaml") == "cannot read config 'x.yaml': No such file or directory"


def test_yaml_syntax_error_has_line_number(in_tmp):
    path = write(in_tmp, "model:\n  lr: 0.5\n  features: a: b\n", name="x.yaml")
    assert error(load_config, Top, path) == "x.yaml:3: invalid YAML (mapping values are not allowed here)"


def test_top_level_list(in_tmp):
    path = write(in_tmp, "- 1\n- 2\n")
    assert error(load_config, Top, path) == "config.yaml: the top level must be a mapping, got [1, 2]"


def test_top_level_scalar(in_tmp):
    path = write(in_tmp, "just text\n")
    assert error(load_config, Top, path) == "config.yaml: the top level must be a mapping, got 'just text'"


@pytest.mark.parametrize("text", [".inf", "-.inf", ".nan", ".NaN", "1e999", "1.0e+400"])
def test_a_float_must_be_finite(in_tmp, text):
    """NaN and infinity would only show up as NaN metrics at the end of a run; they are refused here."""
    assert error(load_config, Top, None, [f"model.lr={text}"]).startswith("override: model.lr must be a finite number")
    assert error(load_config, Top, write(in_tmp, f"model:\n  lr: {text}\n")).startswith(
        "config.yaml: model.lr must be a finite number, got "
    )


def test_finite_applies_to_unbounded_floats_and_list_items():
    @dataclass
    class Floats:
        scale: float = 1.0
        weights: list[float] = field_range([1.0])

    assert error(from_dict, Floats, {"scale": float("nan")}) == "config: scale must be a finite number, got nan"
    assert error(from_dict, Floats, {"weights": [1.0, float("-inf")]}) == (
        "config: weights[1] must be a finite number, got -inf"
    )
    assert from_dict(Floats, {"scale": 1e308, "weights": [-2.5]}) == Floats(1e308, [-2.5])


def test_min_items():
    @dataclass
    class Sweep:
        explorers: list[str] = field_range(["a"], min_items=1)
        tags: list[str] = field_range([])

    assert error(load_config, Sweep, None, ["explorers=[]"]) == (
        "override: explorers must have at least 1 item(s), got []"
    )
    assert from_dict(Sweep, {"explorers": ["b"], "tags": []}) == Sweep(["b"], [])
