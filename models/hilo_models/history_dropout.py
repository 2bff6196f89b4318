"""Ego history dropout: training rows that see only the agent's present.

A model fed its own past motion learns to continue it (the copycat failure of behaviour cloning):
in closed loop a vehicle that has not been speeding up keeps not speeding up, whatever the command
says. On a drawn share of the training rows the agent's past steps are blanked (invalid, as for an
agent that has just appeared) and its present acceleration zeroed, so that those rows must be
predicted from the present state, the scene and the command alone.
"""

from __future__ import annotations

import numpy as np

from . import schema

ACCEL = schema.HIST_FEATURES.index("accel")


def drop_history(batch: dict[str, np.ndarray], share: float, rng: np.random.Generator) -> np.ndarray:
    """Blank the past of a `share` of the batch's rows in place (agent_hist (B, T_H, F): every
    step but the last zeroed, valid flag included, and the last step's acceleration zeroed);
    returns the mask (B,) of the rows blanked."""
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"history dropout share {share} is not in [0, 1]")
    hist = batch["agent_hist"]
    rows = rng.random(len(hist)) < share
    hist[rows, :-1, :] = 0.0
    hist[rows, -1, ACCEL] = 0.0
    return rows
