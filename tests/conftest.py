"""Shared fixtures: one short simulated road reused by the sensing tests."""

import pytest

from flowtrack.traffic import Road, TrafficConfig, simulate_traffic


@pytest.fixture(scope="session")
def short_road():
    return Road(n_lanes=2, lane_width_m=3.5, length_m=400.0)


@pytest.fixture(scope="session")
def free_traffic(short_road):
    """Ten minutes of free traffic on 400 m of two lanes."""
    return simulate_traffic(short_road, TrafficConfig(warmup_s=40.0), 600.0, seed=11)
