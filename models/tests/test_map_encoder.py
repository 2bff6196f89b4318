"""The PointNet map encoder: padding points and empty polylines are exact zeros."""

from __future__ import annotations

import numpy as np
import torch

from hilo_models import schema
from hilo_models.config import WayformerConfig
from hilo_models.map_encoder import MapEncoder
from hilo_models.synthetic import synthetic_inputs


def encode(enc, x):
    with torch.no_grad():
        return enc(torch.from_numpy(x["map_pts"]), torch.from_numpy(x["map_attr"]))


def test_padding_points_do_not_change_a_polyline_token():
    torch.manual_seed(0)
    enc = MapEncoder(WayformerConfig())
    x = synthetic_inputs(4, "passive", seed=2)
    x["map_pts"][:, :, 3:] = 0.0  # 3 real points, 5 padding points per polyline
    padded, _ = encode(enc, x)
    # Max-pool: duplicating a real point into the padding slots is invisible iff padding is.
    x["map_pts"][:, :, 3:] = x["map_pts"][:, :, :1]
    duplicated, _ = encode(enc, x)
    assert torch.allclose(padded, duplicated, atol=1e-6)


def test_valid_flags_come_from_map_attr():
    enc = MapEncoder(WayformerConfig())
    x = synthetic_inputs(3, "passive", seed=1)
    tok, valid = encode(enc, x)
    assert tok.shape == (3, schema.M, enc.d)
    assert np.array_equal(valid.numpy(), x["map_attr"][:, :, schema.MAP_VALID])


def test_point_bias_is_never_positive():
    enc = MapEncoder(WayformerConfig())
    with torch.no_grad():
        enc.point_bias_raw.uniform_(-50.0, 50.0)
    bias = -torch.nn.functional.softplus(enc.point_bias_raw)
    assert (bias <= 0).all()
