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


def test_non_finite_numbers_and_wrong_tuple_lengths_are_refused_at_parse_time():
    for value in ("nan", "inf", "-Infinity"):
        with pytest.raises(ConfigError, match=rf"lr: '{value}' is not a finite number"):
            override(Outer(), [f"lr={value}"])


def test_train_and_model_configs_refuse_out_of_range_values():
    from traj2action.train.config import TRAIN_PRESETS

    tiny = TRAIN_PRESETS["tiny"]
    with pytest.raises(ConfigError, match="not a finite number"):
        override(tiny, ["schedule.min_lr=nan"])
    with pytest.raises(ConfigError, match=r"optim\.betas\[?\]?: expected 2 values, got 3"):
        override(tiny, ["optim.betas=0.9,0.95,0.99"])
    bad = {
        "optim.betas=0.9,1.5": "optim.betas must be two numbers in",
        "optim.eps=0": "optim.eps > 0",
        "schedule.decay_steps=0": "decay_steps >= 1",
        "model.vlm.depth=0": r"vlm\.depth must be >= 1",
        "model.vision.patch_size=0": r"vision\.patch_size must be >= 1",
        "model.chunk=0": "chunk must be >= 1",
        "model.environment_state_dim=-1": "environment_state_dim must be >= 0",
    }
    for assignment, message in bad.items():
        with pytest.raises(ConfigError, match=message):
            override(tiny, [assignment]).validate()
