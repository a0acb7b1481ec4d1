"""The UAS tracking controller: the design pinned, reached by two routes, without solver warnings."""

from __future__ import annotations

import numpy as np
import pytest

from lftgym.control import hinf_norm
from lftgym.control.plant import FeedbackPlant
from lftgym.systems.uas.actuators import Actuators
from lftgym.systems.uas.closed_loop import ClosedLoop
from lftgym.systems.uas.controller import DEFAULT_WEIGHTS, default_controller, design_controller, design_plant
from lftgym.systems.uas.trim import trim
from lftgym.systems.uas.wind import dryden_params
from test_hinf import value_iteration_gain

# The design must not warn (cvxpy's "Solution may be inaccurate" among others): a warning fails.
pytestmark = pytest.mark.filterwarnings("error::UserWarning")

# Pinned values, as the design printed them (1 and 2 BLAS threads gave the same bits). The levels
# come from a bisection whose verdicts are far from rounding; were one to flip on another machine,
# the level would move by at most the final bracket, rtol = 1e-9 of it: hence rel=2e-9. The gain
# moves with the level by less than that (dK/dgamma gamma / K < 1 here), hence rel=2e-9 for |K|.
# A flip moves the spectral radius by 2e-14 (d rho / d ln gamma is 2e-5), its rounding is 1e-13;
# the linear loop's norm by about 1e-9 (the sweep itself is deterministic): rel=1e-8.
GAMMA_OPT = 0.2737186572048813
GAMMA = 0.3284623886458576
SUM_ABS_GAIN = 10.099871712667259
MAX_ABS_GAIN = 2.6396527044328573
DESIGN_RADIUS = 0.9980074689275766
LINEAR_LOOP_NORM = 2.198289153420332


@pytest.fixture(scope="module")
def controller():
    return design_controller()


@pytest.fixture(scope="module")
def plant():
    weights = dict(DEFAULT_WEIGHTS)
    return design_plant(trim(25.0), Actuators(), 0.02, weights, dryden_params("light").sigmas)


def test_design_is_pinned(controller):
    assert controller.gamma_opt == pytest.approx(GAMMA_OPT, rel=2e-9)
    assert controller.gamma == pytest.approx(1.2 * controller.gamma_opt, rel=1e-15)
    assert controller.gamma == pytest.approx(GAMMA, rel=2e-9)
    K = controller.gain
    assert np.abs(K).sum() == pytest.approx(SUM_ABS_GAIN, rel=2e-9)
    assert np.abs(K).max() == pytest.approx(MAX_ABS_GAIN, rel=2e-9)
    assert np.abs(controller.design_loop.poles).max() == pytest.approx(DESIGN_RADIUS, abs=1e-11)
    # default_controller is the same design
    assert np.abs(default_controller().gain - K).max() <= 1e-15 * np.abs(K).max()


def test_design_loop_is_certified_and_the_case_study_loop_is_stable(controller):
    design_norm = hinf_norm(controller.design_loop)[0]
    assert design_norm < controller.gamma
    # The case study's linear loop (the EOM at trim closed with the controller, from the normalised
    # disturbance d to x_bar) has the design loop's slowest pole, and its norm moves with the gain.
    linear = ClosedLoop().linear_closed_loop()
    assert np.abs(linear.poles).max() == pytest.approx(DESIGN_RADIUS, abs=1e-11)
    assert hinf_norm(linear)[0] == pytest.approx(LINEAR_LOOP_NORM, rel=1e-8)


def test_gain_agrees_with_the_game_recursion(controller, plant):
    # scipy's QZ on the symplectic pencil against the game's dynamic-programming recursion at
    # the same level: exact to rounding both (1.8e-12 apart seen); 1e-9 leaves room for the
    # recursion's stopping error.
    X, K = value_iteration_gain(FeedbackPlant.split(plant, 4), controller.gamma)
    assert np.abs(K - controller.gain).max() <= 1e-9 * np.abs(K).max()

