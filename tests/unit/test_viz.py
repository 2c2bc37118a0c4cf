"""The visualization adapter's pure helpers: frame change of forecasts, edges, trails, colours.

The adapter end to end (two processes logging one recording into a save server) is in
tests/procs/test_viz.py.
"""

from __future__ import annotations

import numpy as np

from flowfl.viewer import arena, forecasts, palette


def test_arena_paths_on_a_hand_made_pose() -> None:
    # Observer at (2, 1) facing -x: frame +x is arena -x, frame +y is arena -y.
    obs, pred, tru = forecasts.arena_paths((2.0, 1.0, np.pi), [[0.0, 0.0], [1.0, 0.0]], [[1.0, 1.0]], [[2.0, 0.0]])
    np.testing.assert_allclose(obs, [[2, 1], [1, 1]], atol=1e-12)
    np.testing.assert_allclose(pred, [[1, 1], [1, 0]], atol=1e-12)
    np.testing.assert_allclose(tru, [[1, 1], [0, 1]], atol=1e-12)
    assert forecasts.arena_paths((0.0, 0.0, 0.0), [[0.0, 0.0]], [[1.0, 0.0]])[2] is None


def test_helpers() -> None:
    assert arena.undirected([(0, 1), (1, 0), (2, 1), (3, 3)]).tolist() == [[0, 1], [1, 2]]
    tr = arena.Trails(2, length=3)
    for i in range(5):
        tr.push(np.array([[i, 0.0, 0.0], [0.0, i, 0.0]]))
    assert tr.ordered()[0, :, 0].tolist() == [2, 3, 4]
    colors = arena.state_colors(3, {0, 1}, {0: "LEARNING", 1: "IDLE"})
    assert colors[2] == palette.KILLED_COLOR and colors[0] == palette.STATE_COLORS["LEARNING"]
