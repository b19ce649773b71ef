"""Transition math: key-frames hit at the centres, continuity bounds, dominance, the spline baseline."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from visemespace.daemon.speech.transitions import (
    Method,
    TransitionError,
    catmull_rom,
    dominance,
    dominance_parameters,
    dominance_peaks,
    dominance_weights,
    frame_times,
    linear,
    max_step,
    parse_method,
    rms_jerk,
    smooth,
    trajectory,
    viseme_blend,
    weights,
)


def _sequence(seed: int, s: int = 8, k: int = 4) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    centres = np.cumsum(rng.uniform(0.05, 0.25, s))
    keys = rng.normal(0, 3, (s, k))
    return centres, keys


@pytest.mark.parametrize("fn", [linear, smooth, catmull_rom])
def test_hits_every_key_frame_at_its_centre(fn) -> None:
    centres, keys = _sequence(1)
    np.testing.assert_allclose(fn(centres, centres, keys), keys, atol=1e-12)


@pytest.mark.parametrize(("fn", "slope"), [(linear, 1.0), (smooth, 1.5)])
def test_frame_steps_bounded_by_key_spacing(fn, slope: float) -> None:
    centres, keys = _sequence(2)
    rate = 100.0
    t = frame_times(centres[-1] + 0.2, rate)
    path = fn(t, centres, keys)
    speed = np.linalg.norm(np.diff(keys, axis=0), axis=1) / np.diff(centres)
    assert max_step(path) <= slope * speed.max() / rate + 1e-9
    assert np.all(np.isfinite(path))


def test_smooth_has_zero_velocity_at_key_frames_and_is_smoother_than_linear() -> None:
    centres, keys = _sequence(3)
    eps = 1e-7
    for c in centres[1:-1]:
        ahead, behind = smooth(np.array([c + eps]), centres, keys), smooth(np.array([c - eps]), centres, keys)
        v = (ahead - behind) / (2 * eps)
        assert np.abs(v).max() < 1e-3
    t = frame_times(centres[-1], 200.0)
    lin = linear(t, centres, keys)
    assert rms_jerk(smooth(t, centres, keys), 200.0) < rms_jerk(lin, 200.0)


def test_hold_outside_the_centres() -> None:
    centres, keys = _sequence(4)
    t = np.array([centres[0] - 1.0, centres[-1] + 1.0])
    for fn in (linear, smooth, catmull_rom):
        out = fn(t, centres, keys)
        np.testing.assert_allclose(out[0], keys[0])
        np.testing.assert_allclose(out[1], keys[-1])


def test_dominance_weights_are_normalised_and_never_nan_far_away() -> None:
    centres = np.array([0.0, 0.1, 100.0])
    w = dominance_weights(np.array([-500.0, 0.05, 50.0, 1e4]), centres, np.ones(3), np.full(3, 50.0),
                          np.full(3, 50.0))
    assert np.all(np.isfinite(w))
    np.testing.assert_allclose(w.sum(axis=1), 1.0)
    assert w[0, 2] < 1e-12 and w[0, 0] > w[0, 1] and w[3, 2] == pytest.approx(1.0)


def test_strong_narrow_bilabial_reaches_its_target_between_vowels() -> None:
    # open vowel (10) - bilabial (1) - open vowel (10): 80 ms apart
    keys = np.zeros((15, 2))
    keys[10] = [10.0, 0.0]
    keys[1] = [-2.0, 0.0]
    centres = np.array([0.0, 0.08, 0.16])
    visemes = [10, 1, 10]
    out = trajectory(Method.DOMINANCE, centres, centres, visemes, keys)
    assert out[1, 0] < 0.0  # at the bilabial's centre the lips are past the neutral closure
    weak = dominance(centres, centres, keys[visemes], alpha=np.ones(3), theta_ant=np.full(3, 8.0),
                     theta_car=np.full(3, 8.0))
    assert weak[1, 0] > out[1, 0] + 2.0  # with equal, broad dominance the vowels pull it open


def test_dominance_anticipates_rounding_earlier_than_it_carries_over() -> None:
    keys = np.zeros((15, 1))
    keys[14] = [1.0]  # U
    c = np.array([0.0, 0.5, 1.0])
    t = np.array([0.5 - 0.15, 0.5 + 0.15])
    out = trajectory(Method.DOMINANCE, t, c, [0, 14, 0], keys)
    assert out[0, 0] > out[1, 0]  # theta_anticipatory < theta_carryover for rounded vowels


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from(list(Method)))
def test_paths_stay_in_the_convex_hull_of_the_key_frames(seed: int, method: Method) -> None:
    rng = np.random.default_rng(seed)
    s = int(rng.integers(1, 12))
    centres = np.cumsum(rng.uniform(0.02, 0.3, s))
    visemes = rng.integers(0, 15, s)
    vk = rng.normal(0, 1, (15, 3))
    t = frame_times(centres[-1] + 0.1, 60.0)
    out = trajectory(method, t, centres, visemes.tolist(), vk)
    used = vk[visemes]
    assert np.all(out >= used.min(axis=0) - 1e-9) and np.all(out <= used.max(axis=0) + 1e-9)


def test_coincident_centres_are_spread_not_rejected() -> None:
    out = linear(np.array([0.0, 1.0]), np.array([0.5, 0.5]), np.array([[0.0], [1.0]]))
    np.testing.assert_allclose(out[:, 0], [0.0, 1.0])


def test_bad_inputs() -> None:
    with pytest.raises(TransitionError, match="keys must be"):
        linear(np.zeros(3), np.zeros(2), np.zeros((3, 2)))
    with pytest.raises(TransitionError, match="no key-frames"):
        smooth(np.zeros(3), np.zeros(0), np.zeros((0, 2)))
    with pytest.raises(TransitionError, match="transition method must be one of linear, smooth, dominance, "
                                              "got 'cubic'"):
        trajectory("cubic", np.zeros(2), np.zeros(1), [1], np.zeros((15, 2)))  # type: ignore[arg-type]
    with pytest.raises(TransitionError, match="frame rate"):
        frame_times(1.0, 0.0)
    with pytest.raises(TransitionError, match="magnitudes"):
        dominance(np.zeros(2), np.zeros(1), np.zeros((1, 2)), alpha=np.zeros(1), theta_ant=np.ones(1),
                  theta_car=np.ones(1))


def _path(context: list[tuple[int, float]], keys: np.ndarray, rate: float = 1000.0
          ) -> tuple[np.ndarray, np.ndarray, list[tuple[float, float]]]:
    """Dominance path (T,) of the first coordinate through ``context`` [(viseme, duration s)] from t = 0."""
    spans, t0 = [], 0.0
    for _, d in context:
        spans.append((t0, t0 + d))
        t0 += d
    centres = np.array([(a + b) / 2 for a, b in spans])
    t = np.arange(0.0, t0, 1.0 / rate)
    return t, trajectory(Method.DOMINANCE, t, centres, [v for v, _ in context], keys)[:, 0], spans


def _onset(t: np.ndarray, path: np.ndarray, start: float, end: float, fraction: float) -> float:
    """Seconds before ``start`` at which ``path`` first reaches ``fraction`` of its peak within [start, end]."""
    peak = path[(t >= start) & (t <= end)].max()
    return start - float(t[np.argmax(path >= fraction * peak)])


@pytest.mark.parametrize("context", [
    [(0, 0.3), (4, 0.07), (14, 0.2), (0, 0.3)],                        # pause, t, u
    [(12, 0.15), (7, 0.09), (4, 0.06), (14, 0.2), (0, 0.3)],           # i s t u ("lease tool")
    [(12, 0.15), (7, 0.09), (4, 0.06), (5, 0.06), (14, 0.2), (0, 0.3)],  # i s t k u
])
def test_rounded_vowel_protrusion_starts_100_to_200_ms_before_the_vowel(context) -> None:
    # protrusion only on U: the path is the share of the rounding gesture. Published onsets of lip protrusion
    # for a rounded vowel lie ~100-200 ms before its acoustic onset (Bell-Berti & Harris 1982; Perkell &
    # Matthies 1992); onset read as 10 % and 20 % of the protrusion reached in the vowel
    keys = np.zeros((15, 1))
    keys[14] = 1.0
    t, path, spans = _path(context, keys)
    u = [v for v, _ in context].index(14)
    for fraction in (0.1, 0.2):
        lead = _onset(t, path, *spans[u], fraction)
        assert 0.100 <= lead <= 0.200, (fraction, lead)
    assert path[np.searchsorted(t, spans[u][0])] > 0.4  # well under way at the vowel's acoustic onset


def test_rounding_is_anticipated_further_than_it_is_carried_over() -> None:
    keys = np.zeros((15, 1))
    keys[14] = 1.0
    t, path, spans = _path([(0, 0.3), (4, 0.07), (14, 0.2), (4, 0.07), (0, 0.3)], keys)
    a, b = spans[2]
    before = _onset(t, path, a, b, 0.2)
    after = float(t[len(t) - 1 - np.argmax(path[::-1] >= 0.2 * path[(t >= a) & (t <= b)].max())]) - b
    assert before > after + 0.02


def test_bilabial_closure_starts_before_its_segment() -> None:
    # open vowel (1.0) - b (-0.3: lips pressed) - open vowel; the lips reach closure at the stop's acoustic
    # onset, still closing (Lofqvist & Gracco 1997): most of the closing is done before the segment starts
    keys = np.zeros((15, 1))
    keys[10], keys[1] = 1.0, -0.3
    context = [(10, 0.15), (1, 0.07), (10, 0.15)]
    t, path, spans = _path(context, keys)
    onset = spans[1][0]
    at_onset = path[np.searchsorted(t, onset)]
    assert at_onset < 0.0  # already past the closed-lip neutral (0) at the acoustic onset
    closing_began = onset - t[np.argmax((t > 0.05) & (path < 0.9))]
    assert 0.05 <= closing_began <= 0.15
    centred = dominance(t, np.array([(a + b) / 2 for a, b in spans]), keys[[10, 1, 10]],
                        alpha=np.array([1.0, 12.0, 1.0]), theta_ant=np.array([8.0, 25.0, 8.0]),
                        theta_car=np.array([10.0, 25.0, 10.0]))[:, 0]
    assert at_onset < centred[np.searchsorted(t, onset)] - 0.05  # earlier than the gesture centred on it
    inside = (t >= spans[1][0]) & (t <= spans[1][1])
    assert path[inside].min() == pytest.approx(path.min())  # still tightest inside the segment


def test_dominance_peaks_lead_their_centre() -> None:
    lone = dominance_weights(np.arange(-0.2, 0.2, 0.001), dominance_peaks(np.array([0.0]), np.array([0.05])),
                             np.ones(1), np.ones(1), np.ones(1))
    assert lone.shape == (400, 1) and np.all(lone == 1.0)
    a, ta, tc, lead = dominance_parameters([0, 1, 14])
    assert lead[1] > 0 and lead[2] > lead[1] and ta[2] < tc[2] and ta[1] < tc[1]
    t = np.arange(-0.5, 0.5, 0.001)
    w = dominance_weights(t, dominance_peaks(np.array([-2.0, 0.0, 2.0]), np.array([0.0, 0.05, 0.0])),
                          np.ones(3), np.array([0.0, 10.0, 0.0]), np.array([0.0, 10.0, 0.0]))
    assert t[np.argmax(w[:, 1])] == pytest.approx(-0.05, abs=1e-3)  # flat neighbours: the peak shows


def test_gain_removes_a_segment_exactly_and_zero_gain_everywhere_is_an_error() -> None:
    centres = np.array([0.0, 0.1, 0.2])
    t = np.linspace(-0.1, 0.3, 9)
    w = dominance_weights(t, centres, np.ones(3), np.full(3, 10.0), np.full(3, 10.0), gain=np.array([1, 0, 1]))
    assert np.all(w[:, 1] == 0.0)
    np.testing.assert_allclose(w, dominance_weights(t, centres[[0, 2]], np.ones(2), np.full(2, 10.0),
                                                    np.full(2, 10.0))[:, [0, 0, 1]] * [1, 0, 1])
    with pytest.raises(TransitionError, match="positive gain"):
        dominance_weights(t, centres, np.ones(3), np.ones(3), np.ones(3), gain=np.zeros(3))


@pytest.mark.parametrize("method", list(Method))
def test_every_method_is_a_weighting_of_the_key_frames(method: Method) -> None:
    centres, keys = _sequence(5)
    visemes = list(range(1, 9))
    t = frame_times(centres[-1] + 0.2, 50.0)
    w = weights(method, t, centres, visemes)
    np.testing.assert_allclose(w.sum(axis=1), 1.0)
    assert np.all(w >= 0)
    vk = np.zeros((15, keys.shape[1]))
    vk[visemes] = keys
    np.testing.assert_allclose(trajectory(method, t, centres, visemes, vk), w @ keys, atol=1e-12)


def test_viseme_blend_names_the_two_heaviest_visemes() -> None:
    w = np.array([[0.7, 0.2, 0.1], [0.1, 0.1, 0.8], [1.0, 0.0, 0.0], [0.25, 0.5, 0.25]])
    out = viseme_blend(w, [1, 10, 1])
    # the heaviest segment's viseme, then the heaviest segment of another viseme; row 2: only p/b/m;
    # row 3: A: (0.5) over a p/b/m segment (0.25), although the two p/b/m segments add up to as much
    np.testing.assert_array_equal(out, [[1, 10, 49], [1, 10, 56], [1, 1, 63], [10, 1, 42]])


def test_methods_parse_from_their_names_and_nothing_else() -> None:
    assert [m.value for m in Method] == ["linear", "smooth", "dominance"]  # the CLI's --method spellings
    for m in Method:
        assert parse_method(m.value) is m and parse_method(m) is m
    for bad in ("cubic", "Linear", "", None, 1):
        with pytest.raises(TransitionError, match=f"the transition method must be one of linear, smooth, "
                                                  f"dominance, got {bad!r}"):
            parse_method(bad)


def test_the_methods_differ() -> None:
    """Each member selects its own weighting: none is an alias of another."""
    t = np.linspace(0.0, 1.0, 41)
    centres, visemes = np.array([0.1, 0.5, 0.9]), [1, 10, 14]
    w = {m: weights(m, t, centres, visemes) for m in Method}
    for a in Method:
        for b in Method:
            if a is not b:
                assert np.abs(w[a] - w[b]).max() > 0.05, (a, b)
