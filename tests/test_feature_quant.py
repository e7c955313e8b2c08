"""8-bit teacher features (cache.quant): the round trip is within half a quantisation step of every value, for
both schemes, on data with outlier channels and high-norm tokens; what is not finite stays marked."""

from __future__ import annotations

import numpy as np
import pytest

from cache.quant import QMAX, QUANT_SCHEMES, dequantize, quantize


def _features(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((2, 3, 64, 256)).astype(np.float32)  # (F, M, S, D)
    x[..., rng.choice(256, 3, replace=False)] *= 100.0  # massive-activation channels
    x[:, :, rng.choice(64, 2, replace=False)] *= 10.0  # high-norm tokens
    return x


@pytest.mark.parametrize("scheme", QUANT_SCHEMES)
def test_round_trip_is_within_half_a_step_of_every_value(scheme):
    x = _features()
    codes, scale, channel = quantize(x, scheme)
    assert codes.dtype == np.int8 and codes.shape == x.shape and scale.shape == x.shape[:-1]
    assert int(codes.min()) >= -QMAX and int(codes.max()) <= QMAX
    assert (channel is None) == (scheme == "token")
    step = scale[..., None] * (1.0 if channel is None else channel[..., None, :])  # (F, M, S, D)
    err = np.abs(dequantize(codes, scale, channel) - x)
    # Half a step from rounding, plus float32 arithmetic on values up to ~1e3 (a few ulps).
    assert (err <= 0.5 * step * (1 + 1e-5) + 1e-6 * np.abs(x)).all(), float((err / step).max())
    # Each token's largest (scaled) value maps to +-127: no code range is wasted.
    assert (np.abs(codes).max(axis=-1) == QMAX).all()


def test_channel_scales_keep_ordinary_channels_that_token_scales_lose():
    x = _features(1)
    ordinary = np.abs(x).mean(axis=(0, 1, 2)) < 5.0  # all but the 100x channels
    rel = {}
    for scheme in QUANT_SCHEMES:
        xd = dequantize(*quantize(x, scheme))
        rel[scheme] = float(np.abs(xd - x)[..., ordinary].mean() / np.abs(x[..., ordinary]).mean())
    assert rel["token_channel"] < 0.01 < 0.1 < rel["token"], rel


@pytest.mark.parametrize("scheme", QUANT_SCHEMES)
def test_non_finite_tokens_stay_nan_and_zero_tokens_stay_zero(scheme):
    x = _features(2)
    x[0, 1, 5, 7] = np.nan
    x[1, 2, 9] = 0.0
    codes, scale, channel = quantize(x, scheme)
    xd = dequantize(codes, scale, channel)
    assert np.isnan(scale[0, 1, 5]) and np.isnan(xd[0, 1, 5]).all() and (codes[0, 1, 5] == 0).all()
    assert (xd[1, 2, 9] == 0).all() and np.isfinite(scale[1, 2, 9])
    assert np.isfinite(np.delete(xd[0, 1], 5, axis=0)).all()  # one bad token spoils no other


def test_unknown_scheme_is_an_error():
    with pytest.raises(ValueError, match="unknown 8-bit feature scheme 'block'"):
        quantize(np.zeros((1, 4, 8), np.float32), "block")
