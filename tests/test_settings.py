"""Typed TOML settings: defaults, overrides, round trip, and errors that name the key."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field

import pytest

from lftgym.errors import ConfigError
from pipeline.study.settings import from_mapping, load, merge, to_toml


@dataclass(frozen=True)
class Inner:
    samples: int = 100
    sigma: float = 1e-3
    names: list[str] = field(default_factory=lambda: ["a", "b"])


@dataclass(frozen=True)
class Outer:
    name: str = "uas"
    quick: bool = False
    m_values: list[int] | None = None
    inner: Inner = field(default_factory=Inner)


def test_defaults_and_file_and_overrides(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('name = "pendulum"\n[inner]\nsamples = 7\nsigma = 1\n')
    config = load(Outer, path, {"inner": {"names": ["x"]}, "m_values": [1, 2]})
    assert config == Outer(name="pendulum", m_values=[1, 2], inner=Inner(samples=7, sigma=1.0, names=["x"]))
    assert isinstance(config.inner.sigma, float)


def test_round_trip_through_toml():
    config = Outer(m_values=[1, 2], inner=Inner(samples=3))
    assert from_mapping(Outer, tomllib.loads(to_toml(config))) == config


@pytest.mark.parametrize("data, message", [
    ({"nam": "x"}, "unknown key\\(s\\) 'nam'"),
    ({"inner": {"samples": "ten"}}, "inner.samples must be an integer"),
    ({"inner": {"sampels": 3}}, "unknown key\\(s\\) 'sampels' in \\[inner\\]"),
    ({"quick": 1}, "quick must be a bool"),
    ({"m_values": [1, "2"]}, "m_values\\[1\\] must be an integer"),
    ({"inner": 3}, "inner must be a table"),
])
def test_errors_name_the_key(data, message):
    with pytest.raises(ConfigError, match=message):
        from_mapping(Outer, data)


def test_merge_rejects_unknown_and_bad_file(tmp_path):
    with pytest.raises(ConfigError, match="unknown key 'inner.zzz'"):
        merge(Outer(), {"inner": {"zzz": 1}})
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load(Outer, bad)
    with pytest.raises(ConfigError, match="does not exist"):
        load(Outer, tmp_path / "missing.toml")
