"""Ego history dropout blanks the past of a drawn share of rows and nothing else."""

from __future__ import annotations

import numpy as np
import pytest

from hilo_models import schema
from hilo_models.history_dropout import ACCEL, drop_history


def batch(rows: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(3)
    hist = rng.normal(size=(rows, schema.T_H, len(schema.HIST_FEATURES))).astype(np.float32)
    hist[..., schema.HIST_VALID] = 1.0
    return {"agent_hist": hist, "agent_attr": rng.normal(size=(rows, 4)).astype(np.float32)}


def test_blanked_rows_keep_only_their_present_state_but_its_acceleration():
    b = batch(400)
    before = {k: v.copy() for k, v in b.items()}
    rows = drop_history(b, 0.5, np.random.default_rng(0))
    hist, old = b["agent_hist"], before["agent_hist"]
    assert 120 < rows.sum() < 280
    assert np.all(hist[rows, :-1] == 0.0)
    assert np.all(hist[rows, -1, ACCEL] == 0.0)
    keep = [i for i in range(len(schema.HIST_FEATURES)) if i != ACCEL]
    assert np.array_equal(hist[rows, -1][:, keep], old[rows, -1][:, keep])
    assert np.array_equal(hist[~rows], old[~rows])
    assert np.array_equal(b["agent_attr"], before["agent_attr"])


@pytest.mark.parametrize("share, blanked", [(0.0, 0), (1.0, 50)])
def test_the_share_bounds_blank_no_row_or_every_row(share, blanked):
    b = batch(50)
    assert drop_history(b, share, np.random.default_rng(1)).sum() == blanked


def test_a_share_outside_the_unit_interval_is_refused():
    with pytest.raises(ValueError, match="not in"):
        drop_history(batch(4), 1.5, np.random.default_rng(0))
