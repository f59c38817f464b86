"""
Threshold alarm: immediate escalation, hysteresis, minimum dwell, settings validation.

Thresholds are exact binary fractions (w = 0.5, c = 0.25, h = 0.0625) and times are
multiples of 1/64 s, so every comparison below is exact in floating point.
"""

import math

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest
from tosm_monitor.alarms import AlarmLevel, AlarmMonitor, AlarmTransition

OK, WARN, CRITICAL = AlarmLevel.OK, AlarmLevel.WARN, AlarmLevel.CRITICAL
W, C, H, D = 0.5, 0.25, 0.0625, 0.25     # warn, critical, hysteresis, dwell [-, -, -, s]
STEP = 1.0 / 64.0                         # sample period [s]
CALM_OK = W + H + STEP                    # clears warn + hysteresis
BAND_WARN = W + H / 2.0                   # above warn, inside its hysteresis band
CALM_WARN = C + H + STEP                  # clears critical + hysteresis, still <= warn
BAND_CRITICAL = C + H / 2.0               # above critical, inside its hysteresis band


def _alarm(dwell=D):
    return AlarmMonitor(W, C, H, dwell)


def _feed(alarm, margins, start=0.0):
    """Feed margins at STEP intervals from ``start``; return [(time, transition)]."""
    out = []
    for k, margin in enumerate(margins):
        t = start + k * STEP
        out.append((t, alarm.update(t, margin)))
    return out


def _levels(alarm, margins, start=0.0):
    levels = []
    for k, margin in enumerate(margins):
        alarm.update(start + k * STEP, margin)
        levels.append(alarm.level)
    return levels


def test_starts_ok_and_stays_ok_above_warn():
    alarm = _alarm()
    assert alarm.level is OK
    assert all(tr is None for _, tr in _feed(alarm, [1.0, W + 1e-9, 0.9]))
    assert alarm.level is OK


@pytest.mark.parametrize('margin, level', [
    (W, WARN), (W - 1e-12, WARN), (C + 1e-12, WARN), (C, CRITICAL), (-1.0, CRITICAL)])
def test_escalation_is_immediate(margin, level):
    alarm = _alarm()
    alarm.update(0.0, 1.0)
    transition = alarm.update(STEP, margin)
    assert transition == AlarmTransition(STEP, OK, level, margin)
    assert alarm.level is level


def test_escalation_from_warn_to_critical_is_immediate():
    alarm = _alarm()
    alarm.update(0.0, BAND_WARN - H)
    assert alarm.level is WARN
    assert alarm.update(STEP, C) == AlarmTransition(STEP, WARN, CRITICAL, C)


def test_raw_level_ignores_hysteresis_and_dwell():
    alarm = _alarm()
    assert [alarm.raw_level(m) for m in (1.0, W, BAND_WARN, C, BAND_CRITICAL, -1.0)] == [
        OK, WARN, OK, CRITICAL, WARN, CRITICAL]


def test_hysteresis_band_holds_the_level_indefinitely():
    alarm = _alarm()
    alarm.update(0.0, W)
    # In the band (w, w + h], and exactly at w + h: never calm enough, however long.
    transitions = _feed(alarm, [BAND_WARN] * 100 + [W + H] * 100, start=STEP)
    assert all(tr is None for _, tr in transitions)
    assert alarm.level is WARN


def test_critical_hysteresis_band_holds_critical():
    alarm = _alarm()
    alarm.update(0.0, C)
    assert all(tr is None for _, tr in _feed(alarm, [BAND_CRITICAL, C + H] * 50, start=STEP))
    assert alarm.level is CRITICAL


def test_dwell_must_elapse_before_de_escalation():
    alarm = _alarm()
    alarm.update(0.0, W)
    n = round(D / STEP)                   # 16 samples: the drop comes at the 17th calm one
    transitions = _feed(alarm, [CALM_OK] * (n + 3), start=STEP)
    changed = [(t, tr) for t, tr in transitions if tr is not None]
    assert changed == [(STEP + D, AlarmTransition(STEP + D, WARN, OK, CALM_OK))]
    assert alarm.level is OK


def test_interrupted_calm_restarts_the_dwell():
    alarm = _alarm()
    alarm.update(0.0, W)
    n = round(D / STEP)
    # Calm for just under the dwell, one sample back in the band, then calm again.
    margins = [CALM_OK] * n + [BAND_WARN] + [CALM_OK] * (n + 1)
    transitions = _feed(alarm, margins, start=STEP)
    changed = [t for t, tr in transitions if tr is not None]
    restart = STEP + (n + 1) * STEP       # first calm sample after the interruption
    assert changed == [restart + D]


def test_escalation_during_dwell_restarts_it():
    alarm = _alarm()
    alarm.update(0.0, W)
    n = round(D / STEP)
    margins = [CALM_OK] * (n - 2) + [C] + [CALM_OK] * (n + 1)
    levels = _levels(alarm, margins, start=STEP)
    assert levels[:n - 2] == [WARN] * (n - 2)
    assert levels[n - 2] is CRITICAL
    assert levels[n - 1:2 * n - 1] == [CRITICAL] * n
    assert levels[2 * n - 1] is OK        # D after the first calm sample past the spike


def test_drop_goes_only_as_far_as_the_worst_calm_sample_in_the_window():
    alarm = _alarm()
    alarm.update(0.0, C)
    n = round(D / STEP)
    # Alternate OK-calm and WARN-calm samples: both are calmer than CRITICAL, so the window
    # runs on, but the worst of them (WARN) is as far as the level may drop.
    margins = [CALM_OK if k % 2 == 0 else CALM_WARN for k in range(n + 1)]
    transitions = _feed(alarm, margins, start=STEP)
    changed = [(t, tr.level) for t, tr in transitions if tr is not None]
    assert changed == [(STEP + D, WARN)]
    # From WARN, only OK-calm samples count: a WARN-calm one resets the window.
    later = STEP + (n + 1) * STEP
    transitions = _feed(alarm, [CALM_OK] * (n + 1), start=later)
    assert [(t, tr.level) for t, tr in transitions if tr is not None] == [(later + D, OK)]


def test_critical_to_ok_in_one_step_when_whole_window_is_ok_calm():
    alarm = _alarm()
    alarm.update(0.0, C)
    n = round(D / STEP)
    transitions = _feed(alarm, [CALM_OK] * (n + 1), start=STEP)
    assert [tr for _, tr in transitions if tr is not None] == [
        AlarmTransition(STEP + D, CRITICAL, OK, CALM_OK)]


def test_zero_dwell_de_escalates_on_the_first_calm_sample():
    alarm = _alarm(dwell=0.0)
    alarm.update(0.0, C)
    assert alarm.update(STEP, CALM_WARN) == AlarmTransition(STEP, CRITICAL, WARN, CALM_WARN)
    assert alarm.update(2 * STEP, CALM_OK) == AlarmTransition(2 * STEP, WARN, OK, CALM_OK)


def test_dwell_uses_sample_times_not_sample_counts():
    alarm = _alarm()
    alarm.update(0.0, W)
    assert alarm.update(1.0, CALM_OK) is None            # window starts
    assert alarm.update(1.0 + D - STEP, CALM_OK) is None
    assert alarm.update(1.0 + D, CALM_OK).level is OK     # two samples, D apart


@pytest.mark.parametrize('margin', [math.nan, math.inf, -math.inf])
def test_non_finite_margin_raises_and_changes_nothing(margin):
    alarm = _alarm()
    alarm.update(0.0, W)
    alarm.update(STEP, CALM_OK)           # dwell running
    with pytest.raises(ValueError, match='non-finite margin'):
        alarm.update(2 * STEP, margin)
    assert alarm.level is WARN
    # The dwell that was running is unaffected.
    n = round(D / STEP)
    transitions = _feed(alarm, [CALM_OK] * n, start=3 * STEP)
    assert [t for t, tr in transitions if tr is not None] == [STEP + D]


@pytest.mark.parametrize('warn, critical, hysteresis, dwell, match', [
    (0.1, 0.3, 0.02, 0.5, 'must be above critical'),
    (0.2, 0.2, 0.02, 0.5, 'must be above critical'),
    (0.3, 0.1, -0.01, 0.5, 'must be >= 0'),
    (0.3, 0.1, 0.02, -0.5, 'must be >= 0'),
    (math.nan, 0.1, 0.02, 0.5, 'finite'),
    (0.3, math.nan, 0.02, 0.5, 'finite'),
    (0.3, 0.1, math.inf, 0.5, 'finite'),
    (0.3, 0.1, 0.02, math.inf, 'finite'),
    (math.inf, 0.1, 0.02, 0.5, 'finite'),
])
def test_configure_validation(warn, critical, hysteresis, dwell, match):
    with pytest.raises(ValueError, match=match):
        AlarmMonitor(warn, critical, hysteresis, dwell)
    alarm = _alarm()
    alarm.update(0.0, W)
    with pytest.raises(ValueError, match=match):
        alarm.configure(warn, critical, hysteresis, dwell)
    # A refused configuration leaves the previous one and the state in place.
    assert (alarm.warn, alarm.critical, alarm.hysteresis, alarm.min_dwell) == (W, C, H, D)
    assert alarm.level is WARN


def test_configure_keeps_the_level_and_applies_at_the_next_sample():
    alarm = _alarm()
    alarm.update(0.0, BAND_WARN)          # WARN
    alarm.update(STEP, W)
    alarm.configure(0.25, 0.125, H, D)    # the current margin is now well clear of warn
    assert alarm.level is WARN            # kept until samples say otherwise
    n = round(D / STEP)
    transitions = _feed(alarm, [W] * (n + 1), start=2 * STEP)
    assert [(t, tr.level) for t, tr in transitions if tr is not None] == [(2 * STEP + D, OK)]
    # Raised thresholds escalate immediately on the next sample.
    alarm.configure(0.75, 0.625, H, D)
    assert alarm.update(10.0, W) == AlarmTransition(10.0, OK, CRITICAL, W)


def test_reset_forgets_level_and_dwell():
    alarm = _alarm()
    alarm.update(0.0, C)
    alarm.update(STEP, CALM_OK)
    alarm.reset()
    assert alarm.level is OK
    assert alarm.update(2 * STEP, CALM_OK) is None
    assert alarm.update(3 * STEP, W) == AlarmTransition(3 * STEP, OK, WARN, W)


def _calm(margin):
    if margin > W + H:
        return OK
    if margin > C + H:
        return WARN
    return CRITICAL


MARGINS = st.sampled_from([1.0, CALM_OK, W + H, BAND_WARN, W, CALM_WARN, C + H,
                           BAND_CRITICAL, C, 0.0, -0.5])
SEQUENCES = st.lists(st.tuples(st.integers(1, 12), MARGINS), min_size=1, max_size=80)


@settings(max_examples=300, deadline=None)
@given(SEQUENCES, st.sampled_from([0.0, D, 3 * D]))
def test_rules_hold_on_random_sequences(sequence, dwell):
    """
    Check the documented rules on random (time step, margin) sequences.

    * the level is never less severe than the thresholds alone give (escalation immediate);
    * an escalation goes exactly to the raw level;
    * a de-escalation to L at time t follows a run of samples, all calmer than the previous
      level and none worse than L, that started at least ``dwell`` before t;
    * transitions are reported exactly when the level changes.
    """
    alarm = _alarm(dwell)
    t = 0.0
    history = []                          # (time, calm level) of every sample
    for steps, margin in sequence:
        t += steps * STEP
        previous = alarm.level
        transition = alarm.update(t, margin)
        history.append((t, _calm(margin)))
        level = alarm.level
        assert level >= alarm.raw_level(margin)
        if level != previous:
            assert transition == AlarmTransition(t, previous, level, margin)
        else:
            assert transition is None
        if level > previous:
            assert level == alarm.raw_level(margin)
        elif level < previous:
            run_start = None
            for time_k, calm_k in reversed(history):
                if calm_k >= previous or calm_k > level:
                    break
                run_start = time_k
            assert run_start is not None and t - run_start >= dwell


@settings(max_examples=300, deadline=None)
@given(SEQUENCES, st.sampled_from([0.0, D, 3 * D]), st.integers(1, 40))
def test_a_batch_run_is_update_sample_by_sample(sequence, dwell, cut):
    """``run`` (the replay's batches, stretches at OK passed at once) is ``update`` in turn."""
    times = list(np.cumsum([steps * STEP for steps, _ in sequence]))
    margins = [margin for _, margin in sequence]
    single, batched = _alarm(dwell), _alarm(dwell)
    expected = [(single.update(t, m), int(single.level)) for t, m in zip(times, margins)]
    levels, transitions = [], []
    for begin in range(0, len(times), cut):                 # batches of ``cut`` samples
        got = batched.run(times[begin:begin + cut], np.array(margins[begin:begin + cut]))
        levels += got[0]
        transitions += got[1]
    assert levels == [level for _, level in expected]
    assert transitions == [t for t, _ in expected if t is not None]
    assert (batched.level, batched._calm_since) == (single.level, single._calm_since)


def test_a_batch_run_stops_at_a_non_finite_margin_as_update_does():
    alarm = _alarm()
    with pytest.raises(ValueError, match='non-finite'):
        alarm.run([0.0, STEP, 2 * STEP], np.array([C, math.nan, 1.0]))
    assert alarm.level == CRITICAL                          # the sample before it counted
