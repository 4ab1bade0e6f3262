"""Observation history: 112-d layout newest first, episode-start padding."""

from __future__ import annotations

import numpy as np
import pytest

from minitaur_hil.robot.observation import INPUT_DIM, OBS_DIM, ObservationHistory, make_observation


def obs(value: float) -> np.ndarray:
    return np.full(OBS_DIM, value)


def test_dimensions_and_start_padding() -> None:
    history = ObservationHistory()
    x0 = history.reset(obs(1.0))
    assert INPUT_DIM == 112 and x0.shape == (112,)
    assert np.all(x0[:72] == 1.0)  # o_0 repeated for the missing past
    assert np.all(x0[72:] == 0.0)  # missing past actions are zeros


def test_newest_first_ordering() -> None:
    history = ObservationHistory()
    history.reset(obs(0.0))
    for t in range(1, 8):
        x = history.push(np.full(8, 10.0 + t - 1), obs(float(t)))
    # After pushes with o_1..o_7: o_7, o_6..o_2 then a_6..a_2 (a_{t} = 10 + t).
    assert np.all(x[:12] == 7.0)
    for k in range(1, 6):
        assert np.all(x[12 * k : 12 * (k + 1)] == 7.0 - k)
        assert np.all(x[72 + 8 * (k - 1) : 72 + 8 * k] == 10.0 + 7 - k)


def test_make_observation_order() -> None:
    o = make_observation(0.1, 0.2, 0.3, 0.4, np.arange(8.0))
    assert list(o[:4]) == [0.1, 0.2, 0.3, 0.4] and list(o[4:]) == list(range(8))


def test_rejects_bad_shapes_and_nan() -> None:
    history = ObservationHistory()
    with pytest.raises(RuntimeError):
        history.push(np.zeros(8), obs(0.0))
    history.reset(obs(0.0))
    with pytest.raises(ValueError, match="8 values"):
        history.push(np.zeros(7), obs(0.0))
    with pytest.raises(ValueError, match="NaN"):
        history.push(np.zeros(8), obs(np.nan))
