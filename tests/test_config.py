import dataclasses

import pytest

from traj2action.config import ConfigError, Registry, diff, from_dict, override, to_dict


@dataclasses.dataclass(frozen=True, kw_only=True)
class Inner:
    width: int = 8
    dims: tuple[int, ...] = (1, 2)
    name: str | None = None


@dataclasses.dataclass(frozen=True, kw_only=True)
class Outer:
    lr: float = 1e-4
    flag: bool = False
    inner: Inner = Inner()


def test_override_nested_and_types():
    cfg = override(Outer(), ["lr=3e-4", "flag=true", "inner.width=16", "inner.dims=4,5,6", "inner.name=x"])
    assert cfg == Outer(lr=3e-4, flag=True, inner=Inner(width=16, dims=(4, 5, 6), name="x"))
    assert Outer().lr == 1e-4  # original untouched


def test_override_errors_name_the_field():
    with pytest.raises(ConfigError, match="no field 'widht'"):
        override(Outer(), ["inner.widht=3"])
    with pytest.raises(ConfigError, match="not a valid int"):
        override(Outer(), ["inner.width=abc"])
    with pytest.raises(ConfigError, match=r"field\.sub=value"):
        override(Outer(), ["lr"])


def test_dict_round_trip_and_diff():
    cfg = Outer(inner=Inner(dims=(3,)))
    assert from_dict(Outer, to_dict(cfg)) == cfg
    assert diff(cfg, Outer()) == ["inner.dims: (3,) != (1, 2)"]
    with pytest.raises(ConfigError, match="unknown fields"):
        from_dict(Outer, {"nope": 1})


def test_registry_unknown_name_lists_known():
    reg = Registry("model")
    reg.register("small", Outer())
    with pytest.raises(ConfigError, match="unknown model preset 'big'; known: small"):
        reg["big"]
    with pytest.raises(ConfigError, match="twice"):
        reg.register("small", Outer())
