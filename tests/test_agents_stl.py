"""Specifications: robustness semantics of the built-in STL fragment, the parser, rtamt."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from agents.stl import Always, And, Atom, Eventually, Not, Or, RtamtSpecification, parse
from lftgym.errors import ConfigError

Y = np.array([0.5, 2.0, -1.0, 3.0, 0.0])
INFO = {"objective": 1.25, "samples": {"y": Y[:, None], "u": np.stack([Y, -Y], axis=1)}}


def test_atoms_and_boolean_operators():
    assert Atom("objective", "<", 2.0).robustness(INFO) == pytest.approx(0.75)
    assert Atom("objective", ">", 2.0).robustness(INFO) == pytest.approx(-0.75)
    np.testing.assert_allclose(Atom("y", "<", 1.0).trace(INFO), 1.0 - Y)
    np.testing.assert_allclose(Atom("u[1]", ">", 0.0).trace(INFO), -Y)
    assert Not(Atom("y", "<", 1.0)).robustness(INFO) == pytest.approx(-0.5)
    both = And((Atom("y", "<", 1.0), Atom("objective", "<", 2.0)))
    np.testing.assert_allclose(both.trace(INFO), np.minimum(1.0 - Y, 0.75))  # scalar broadcast
    either = Or((Atom("y", "<", 1.0), Atom("objective", "<", 2.0)))
    np.testing.assert_allclose(either.trace(INFO), np.maximum(1.0 - Y, 0.75))


def test_temporal_operators_windows():
    x = Atom("y", ">", 0.0)  # robustness = y
    assert Always(x).robustness(INFO) == -1.0
    assert Eventually(x).robustness(INFO) == 3.0
    np.testing.assert_allclose(Always(x, 1, 2).trace(INFO), [-1.0, -1.0, 0.0, 0.0, np.inf])
    np.testing.assert_allclose(Eventually(x, 0, 1).trace(INFO), [2.0, 2.0, 3.0, 3.0, 0.0])
    np.testing.assert_allclose(Always(x, 3).trace(INFO), [0.0, 0.0, np.inf, np.inf, np.inf])
    # brute force over every start time for a bounded window
    for a, b in [(0, 0), (0, 3), (2, 4), (1, 10)]:
        expected = [min(Y[t + a:t + b + 1], default=np.inf) for t in range(Y.size)]
        np.testing.assert_allclose(Always(x, a, b).trace(INFO), expected)


def test_parser_matches_the_objects():
    text = "always[0,inf](y < 2.5) and (objective < 2 or not eventually[1,2] u[0] > 1e1)"
    spec = parse(text)
    expected = min(np.min(2.5 - Y), max(0.75, -np.max(Y[1:3] - 10.0)))
    assert spec.robustness(INFO) == pytest.approx(expected)
    assert spec.signals == {"y", "objective", "u[0]"}
    assert parse("G (y < 4) && F[0, 2] (y > 1.5)").robustness(INFO) == pytest.approx(0.5)
    for bad in ("y <", "always[0,1.5](y < 1)", "y < 1 )", "(y < 1", "y ~ 2", "objective"):
        with pytest.raises(ConfigError):
            parse(bad)


def test_multichannel_signal_needs_a_column():
    with pytest.raises(ConfigError, match=r"u\[i\]"):
        Atom("u", "<", 1.0).trace(INFO)
    with pytest.raises(ConfigError, match="column 5"):
        Atom("u[5]", "<", 1.0).trace(INFO)


def test_rtamt_matches_builtin():
    pytest.importorskip("rtamt")
    spec = RtamtSpecification("always(y <= 2.5)", signals=["y"])
    assert spec.robustness(INFO) == pytest.approx(parse("always[0,inf](y <= 2.5)").robustness(INFO))
    spec = RtamtSpecification("eventually[0:1](y >= 1.0)", signals=["y"])
    assert spec.robustness(INFO) == pytest.approx(1.0)


def test_rtamt_missing_gives_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "rtamt", None)
    with pytest.raises(ConfigError, match=r"lftgym\[stl\]"):
        RtamtSpecification("always(y <= 1)", signals=["y"])
