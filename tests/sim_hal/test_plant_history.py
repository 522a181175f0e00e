"""ButterflyPlant's state history: kept for the sensors that sample the past, or off."""
from __future__ import annotations

import pytest

from gains.models.butterfly import ButterflyParams
from sim_hal.plant import ButterflyPlant, PlantConfig

X0 = [0.0, 0.3, 1.0, 2.0]


def test_without_history_the_plant_moves_the_same_and_refuses_state_at():
    kept = ButterflyPlant(ButterflyParams(), X0, PlantConfig(friction=True))
    off = ButterflyPlant(ButterflyParams(), X0, PlantConfig(friction=True, history_s=0.0))
    for _ in range(50):
        kept.step(0.01, 0.002)
        off.step(0.01, 0.002)
    assert off.x == kept.x and off.normal_force_n == kept.normal_force_n
    assert len(kept.hist) > 1 and len(off.hist) == 0
    t1, *x1 = kept.hist[-10]
    assert kept.state_at(t1) == x1
    with pytest.raises(RuntimeError, match="no history"):
        off.state_at(0.05)


def test_a_negative_history_is_refused():
    with pytest.raises(ValueError, match="history_s"):
        PlantConfig(history_s=-0.1)
