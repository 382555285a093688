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


def _sides_by_band(grid):
    """|Δel| band → (views on the left: Δaz in (−180°, 0), on the right: (0, 180°)) of a (N, 2) grid."""
    azimuth = np.mod(grid[:, 0] + 180.0, 360.0) - 180.0
    band_of = np.abs(grid[:, 1])
    return {band: (int(np.sum((band_of == band) & (azimuth < 0) & (azimuth > -180))),
                   int(np.sum((band_of == band) & (azimuth > 0) & (azimuth < 180))))
            for band in np.unique(band_of)}


def test_the_spread_subset_of_42_sees_each_side_from_one_band_of_elevations():
    sides = _sides_by_band(paper_view_grid_deg(42, subset="spread"))
    assert sides[0.0] == (5, 0) and sides[15.0] == (10, 0)    # left only, low; right only, high
    assert sides[45.0][0] == 0


@pytest.mark.parametrize("azimuths", ["paper", "orbit"])
def test_the_balanced_subset_of_42_sees_both_sides_at_every_elevation_mirror_symmetric(azimuths):
    grid = paper_view_grid_deg(42, azimuths, subset="balanced")
    assert grid.shape == (42, 2) and tuple(grid[0]) == (0.0, 0.0) and len(np.unique(grid, axis=0)) == 42
    for elevation in np.unique(grid[:, 1]):
        row = np.mod(grid[grid[:, 1] == elevation, 0], 360)
        assert len(row) == 6                                               # 42 views over 7 elevations
        np.testing.assert_array_equal(np.sort(row), np.sort(np.mod(-row, 360)))  # left as right
    for left, right in _sides_by_band(grid).values():
        assert left == right > 0
    low, high = (set(grid[grid[:, 1] == el, 0]) for el in (0.0, 15.0))
    assert not low & high                      # neighbouring elevations fill each other's azimuth gaps


@pytest.mark.parametrize("subset", ["spread", "balanced"])
def test_every_subset_size_gives_that_many_distinct_views_starting_at_the_input(subset):
    full = {tuple(v) for v in paper_view_grid_deg()}
    for n in range(1, 85):
        grid = paper_view_grid_deg(n, subset=subset)
        assert len(grid) == n == len(np.unique(grid, axis=0)) and tuple(grid[0]) == (0.0, 0.0), n
        assert {tuple(v) for v in grid} <= full


def test_an_unknown_grid_is_refused():
    with pytest.raises(ValueError, match="azimuths"):
        paper_view_grid_deg(azimuths="dense")
    with pytest.raises(ValueError, match="subset"):
        paper_view_grid_deg(42, subset="random")
