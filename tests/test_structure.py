"""Structure detection of f and h: known systems, the library rule, overrides and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from lftgym import ConfigError, Envelope, NonlinearSystem
from lftgym.systems.small import academic, pendulum
from lftgym.systems.uas import eom, trim
from pipeline.structure import EquationStructure, detect_structure


@pytest.fixture(scope="module")
def uas():
    condition = trim(25.0)
    x0 = condition.x
    box = {"p": (-1, 1), "q": (-1, 1), "r": (-1, 1), "u": (x0[3] - 5, x0[3] + 5), "v": (-5, 5),
           "w": (x0[5] - 5, x0[5] + 5), "phi": (-0.6, 0.6), "theta": (x0[7] - 0.4, x0[7] + 0.4),
           "psi": (-1.0, 1.0)}
    return eom(), Envelope(box), x0, condition.u


def test_academic_structure_is_exact():
    s = academic()
    st = detect_structure(s.system, s.envelope, s.x0, s.u0)
    assert st.states["x1"] == EquationStructure(("x2",), (), frozenset())
    assert st.states["x2"] == EquationStructure(("x1", "x2"), ("x1", "x2"), frozenset())
    assert st.outputs["y"].nonlinear == ("x2",)
    assert st.library("x1", 3).tolist() == [[0, 2, 0], [0, 3, 0]]
    assert st.library("x2", 3).tolist() == [[1, 1, 0]]
    assert st.library("y", 2, output=True).tolist() == [[0, 2, 0]]


def test_identity_output_has_no_nonlinearity():
    s = pendulum()
    st = detect_structure(s.system, s.envelope, s.x0, s.u0)
    assert st.states["theta"].nonlinear == ()
    assert st.states["rate"] == EquationStructure(("theta",), (), frozenset())
    assert all(not eq.nonlinear for eq in st.outputs.values())


def test_uas_structure_matches_the_equations(uas):
    system, env, x0, u0 = uas
    st = detect_structure(system, env, x0, u0)
    # u' = r v - q w - g sin(theta) + Fx / m
    eq = st.states["u"]
    assert eq.nonlinear == ("q", "r", "v", "w", "theta")
    assert eq.linear_only == ("q", "r", "v", "w")
    assert frozenset(("v", "w")) in eq.exclusive and frozenset(("r", "v")) not in eq.exclusive
    assert st.library("u", 3).shape[0] == 4            # r v, q w, theta^2, theta^3
    # q' = G5 p r - G6 (p^2 - r^2) + My / Jy: p and r enter quadratically
    assert st.states["q"] == EquationStructure(("p", "r"), (), frozenset())
    for name in ("pn", "pe", "pd"):
        eq = st.states[name]
        assert set(eq.linear_only) == {"u", "v", "w"}
        assert {frozenset(p) for p in (("u", "v"), ("u", "w"), ("v", "w"))} <= eq.exclusive
    assert "psi" in st.states["pn"].nonlinear and "psi" not in st.states["pd"].nonlinear
    assert st.nonlinear_variables() == ("p", "q", "r", "u", "v", "w", "phi", "theta", "psi")
    assert detect_structure(system, env, x0, u0, method="central") == st


def test_library_rule_by_hand():
    eq = EquationStructure(("a", "b", "c"), ("a",), frozenset({frozenset(("b", "c"))}))
    lib = {tuple(r) for r in eq.library(("a", "b", "c", "d"), 3)}
    want = {(1, 1, 0, 0), (1, 0, 1, 0), (0, 2, 0, 0), (0, 0, 2, 0),
            (1, 2, 0, 0), (1, 0, 2, 0), (0, 3, 0, 0), (0, 0, 3, 0)}
    assert lib == want


def test_override_replaces_fields_and_checks_names(uas):
    system, env, x0, u0 = uas
    st = detect_structure(system, env, x0, u0, override={"u": {"linear_only": ["v", "w"]}})
    assert st.states["u"].linear_only == ("v", "w")
    assert st.library("u", 2).shape[0] > 3             # q^2, r^2 now admissible
    wide = st.with_override({"*": {"exclusive": []}})
    assert all(not eq.exclusive for eq in wide.states.values())
    with pytest.raises(ConfigError, match="unknown variable"):
        detect_structure(system, env, x0, u0, override={"u": {"nonlinear": ["airspeed"]}})
    with pytest.raises(ConfigError, match="unknown state equation"):
        st.with_override({"alpha": {"nonlinear": ["u"]}})
    with pytest.raises(ConfigError, match="unknown key"):
        st.with_override({"u": {"linear": ["u"]}})


def test_real_only_function_needs_central_differences():
    def f(x, u):
        x = np.asarray(x, dtype=float)               # drops imaginary parts
        return np.stack([x[..., 1], -np.sin(x[..., 0]) + np.asarray(u, dtype=float)[..., 0]], axis=-1)

    system = NonlinearSystem(f=f, state_names=("a", "b"), input_names=("c",))
    env = Envelope({"a": (-1, 1), "b": (-1, 1), "c": (-1, 1)})
    with pytest.warns(np.exceptions.ComplexWarning), pytest.raises(ConfigError, match="central"):
        detect_structure(system, env, np.zeros(2), np.zeros(1))
    st = detect_structure(system, env, np.zeros(2), np.zeros(1), method="central")
    assert st.states["b"].nonlinear == ("a",) and st.states["a"].nonlinear == ()
