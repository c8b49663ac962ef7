"""The config registry: names, debug variants, typo suggestions, command-line overrides."""

import dataclasses

import pytest

from vla3d_jax import configs
from vla3d_jax.configs import DemoConfig, UnknownConfigError, cli, get_config, names, register


def test_every_stage_has_a_debug_variant():
    registered = names()
    assert {"demo", "generate_debug", "pretrain_debug"} <= set(registered)
    kinds = {type(get_config(n)) for n in registered}
    for kind in kinds:
        debug = [n for n in names(kind) if n.endswith("_debug")]
        assert debug, f"no *_debug config of kind {kind.__name__} among {names(kind)}"


def test_configs_are_frozen():
    cfg = get_config("demo")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 3  # type: ignore[misc]


def test_unknown_name_suggests_closest():
    with pytest.raises(
        UnknownConfigError,
        match=r"unknown DemoConfig config 'demo_debgu'\. "
        r"Did you mean 'demo_debug'",
    ):
        get_config("demo_debgu", DemoConfig)


def test_wrong_kind_is_unknown():
    @dataclasses.dataclass(frozen=True)
    class Other:
        x: int = 1

    with pytest.raises(UnknownConfigError, match="unknown Other config .demo.. Registered: none"):
        get_config("demo", Other)


def test_register_rejects_duplicates_and_mutable_configs():
    with pytest.raises(ValueError, match="already registered"):
        register("demo", DemoConfig())

    @dataclasses.dataclass
    class Mutable:
        x: int = 1

    with pytest.raises(TypeError, match="frozen"):
        register("mutable_test", Mutable())
    assert "mutable_test" not in names()


def test_cli_selects_and_overrides_nested_fields():
    cfg = cli(DemoConfig, ["--config", "demo_debug", "--seed", "7", "--mesh.data", "2"])
    base = get_config("demo_debug")
    assert cfg == dataclasses.replace(base, seed=7, mesh=dataclasses.replace(base.mesh, data=2))
    assert cli(DemoConfig, ["--config=demo"]) == get_config("demo")
    assert cli(DemoConfig, [], default="demo_debug") == base


def test_cli_reports_typo_and_missing_name(capsys):
    with pytest.raises(SystemExit, match="Did you mean 'demo_debug'"):
        cli(DemoConfig, ["--config", "demo-debug"])
    with pytest.raises(SystemExit, match="--config NAME is required"):
        cli(DemoConfig, [])


def test_field_validation_names_the_field():
    with pytest.raises(ValueError, match=r"DemoConfig\.num_points must be >= 1"):
        DemoConfig(num_points=0)
    with pytest.raises(ValueError, match="TokenizerConfig.vocab_size=700"):
        configs.TokenizerConfig(vocab_size=700)
