"""
Tests of test/committed.py, the README's comparison rule.

The tolerances for committed artefacts pass kernel-sized differences and refuse real
changes.
"""

import json
from pathlib import Path

import numpy as np
import pytest

import committed

ROOT = Path(__file__).resolve().parents[1]


def test_assert_close_is_scale_aware():
    theta = np.array([1.2, -0.8, 9.8e-14, 0.0])
    kernel = theta + np.array([1e-12, -1e-12, 7.9e-13 - 9.8e-14, 1e-13])   # the 7.9e-13
    committed.assert_close(kernel, theta, **committed.LEARNED)
    with pytest.raises(committed.Mismatch, match=r'entry \(1,\)'):
        committed.assert_close(theta + np.array([0, 1e-5, 0, 0]), theta, **committed.LEARNED)
    with pytest.raises(committed.Mismatch, match='shape'):
        committed.assert_close(theta[:3], theta, **committed.LEARNED)
    with pytest.raises(committed.Mismatch, match='non-finite'):
        committed.assert_close(np.r_[theta[:3], np.nan], theta, **committed.LEARNED)


@pytest.mark.parametrize('report', ['objectworld_quick', 'crossdomain_quick'])
def test_report_tolerance_refuses_a_changed_number(report):
    """A committed quick report: a 1e-9 relative wobble passes, 1e-4 or a missing key fails."""
    numbers = committed.flatten_numbers(
        json.loads((ROOT / 'results' / report / 'summary.json').read_text()))
    assert len(numbers) > 20
    key = max(numbers, key=lambda k: abs(numbers[k]))
    wobble = {k: v * (1 + 1e-9) for k, v in numbers.items()}
    assert committed.report_mismatches(wobble, numbers) == {}
    changed = dict(numbers, **{key: numbers[key] * (1 + 1e-4)})
    assert list(committed.report_mismatches(changed, numbers)) == [key]
    missing = {k: v for k, v in numbers.items() if k != key}
    assert list(committed.report_mismatches(missing, numbers)) == [key]


def test_message_comparison_names_the_field():
    from dataclasses import dataclass

    @dataclass
    class Msg:
        task_id: str
        states: np.ndarray
        state_sequence: np.ndarray

    rule = committed.FieldRule(frozenset({'state_sequence'}), **committed.OPTIMISED)
    a = Msg('t', np.array([1, 2], np.uint32), np.array([0.5, 1.5]))
    committed.assert_same_message(Msg('t', a.states.copy(), a.state_sequence + 1e-12), a,
                                  tolerant=rule)
    with pytest.raises(committed.Mismatch, match=r'message\.states'):
        committed.assert_same_message(Msg('t', a.states + 1, a.state_sequence), a, tolerant=rule)
    with pytest.raises(committed.Mismatch, match=r'message\.states'):
        committed.assert_same_message(Msg('t', a.states.astype(np.int64), a.state_sequence), a,
                                      tolerant=rule)
    with pytest.raises(committed.Mismatch, match=r'message\.state_sequence'):
        committed.assert_same_message(Msg('t', a.states, a.state_sequence + 1e-3), a,
                                      tolerant=rule)
