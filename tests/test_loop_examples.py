"""The shipped loops (loops/*.toml) stay in control under the paper's six delay sequences, on seed 0: model 2
always, model 1 where docs/loops.md says it does; and the non-minimum-phase plant at the paper's design speed
loses control with model 1 under rd100 on seed 0 but not with model 2 (docs/loops.md's findings: over 30 seeds
model 2 loses it too at that speed, which is why its file sets its own)."""

import dataclasses
import math

import pytest

from canloop.config.loop import LOOPS_DIR, read_loop
from canloop.nodes.design import DesignChoice
from canloop.sim.loop import simulate

DELAYS = ("ref", "rd75", "rd100", "norm", "gam", "invgam")
LOOP_FILES = sorted(LOOPS_DIR.glob("*.toml"))

#: (loop, delay) pairs in which model 1 loses control on seed 0 (docs/loops.md: none with the shipped designs;
#: model 1's losses on the non-minimum-phase plant are on other seeds)
MODEL1_DIVERGES_SEED0: set[tuple[str, str]] = set()


def _outcome(loop, model: int, delay: str) -> tuple[bool, float]:
    trace = simulate(loop.experiment(model=model, delay=delay, seed=0))
    return trace.summary()["diverged"], trace.ise


def test_every_example_is_shipped():
    assert {p.stem for p in LOOP_FILES} >= {"paper", "first_order_lag", "dc_motor", "third_order_lag",
                                             "second_order_zero", "nonminimum_phase"}


@pytest.mark.parametrize("path", LOOP_FILES, ids=lambda p: p.stem)
def test_model2_stays_in_control_under_every_delay(path):
    loop = read_loop(path)
    for delay in DELAYS:
        diverged, ise = _outcome(loop, 2, delay)
        assert not diverged and math.isfinite(ise), (loop.name, delay, ise)


@pytest.mark.parametrize("path", LOOP_FILES, ids=lambda p: p.stem)
def test_model1_has_the_documented_outcome_under_every_delay(path):
    loop = read_loop(path)
    for delay in DELAYS:
        diverged, ise = _outcome(loop, 1, delay)
        expected = (loop.name, delay) in MODEL1_DIVERGES_SEED0
        assert diverged == expected, (loop.name, delay, ise)
        if not expected:
            assert math.isfinite(ise), (loop.name, delay, ise)


def test_nonminimum_phase_at_the_paper_speed_diverges_with_model1_only():
    # w_m = 1.8 rad/s lies above the zero at s = 1.5 (sweeps/nonminimum_phase_paper_speed.toml); issue 21's figures
    loop = dataclasses.replace(read_loop(LOOPS_DIR / "nonminimum_phase.toml"), design=DesignChoice())
    assert loop.design.wm_rad_s == 1.8 and loop.design.wo_rad_s == 3.6
    diverged1, ise1 = _outcome(loop, 1, "rd100")
    diverged2, ise2 = _outcome(loop, 2, "rd100")
    assert diverged1 and not ise1 < 1e6
    assert not diverged2 and ise2 == pytest.approx(19.79, abs=0.01)
