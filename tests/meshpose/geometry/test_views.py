import numpy as np
import pytest

from meshpose.geometry.views import paper_view_grid_deg


def _far_share(grid):
    return float(np.mean(np.abs(grid[:, 0]) > 90))


def test_the_paper_grid_is_12_by_7_and_mostly_near_the_input():
    grid = paper_view_grid_deg()
    assert grid.shape == (84, 2) and tuple(grid[0]) == (0.0, 0.0)
    assert len(np.unique(grid, axis=0)) == 84
    assert _far_share(grid) == pytest.approx(1 / 12)      # only the Δaz = 180° column lies beyond ±90°


def test_the_orbit_grid_spreads_the_same_count_around_the_orbit():
    paper, orbit = paper_view_grid_deg(), paper_view_grid_deg(azimuths="orbit")
    assert orbit.shape == (84, 2) and tuple(orbit[0]) == (0.0, 0.0)
    assert len(np.unique(orbit, axis=0)) == 84
    np.testing.assert_array_equal(np.unique(orbit[:, 1]), np.unique(paper[:, 1]))   # the paper's elevations
    azimuths = np.sort(np.mod(np.unique(orbit[:, 0]), 360))
    np.testing.assert_allclose(np.diff(azimuths), 30.0)                            # every 30°, all around
    assert _far_share(orbit) == pytest.approx(5 / 12)
    subset = paper_view_grid_deg(24, azimuths="orbit")
    assert len(subset) == 24 and tuple(subset[0]) == (0.0, 0.0)


def test_an_unknown_grid_is_refused():
    with pytest.raises(ValueError, match="azimuths"):
        paper_view_grid_deg(azimuths="dense")
