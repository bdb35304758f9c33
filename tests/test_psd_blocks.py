"""welch_psd transforms modes a block at a time: the block size changes nothing beyond float32 rounding."""

import numpy as np

import pfc_core.psd as psd


def test_mode_blocks_give_the_same_spectra(monkeypatch):
    rng = np.random.default_rng(7)
    x = (rng.standard_normal((600, 6, 5)) + 1j * rng.standard_normal((600, 6, 5))).astype(np.complex64)
    x += 3.0  # a mean to remove
    _, one_block = psd.welch_psd(x, 64, dtype=np.complex64)
    monkeypatch.setattr(psd, "_WORK_ELEMENTS", 1)  # one mode per block
    _, per_mode = psd.welch_psd(x, 64, dtype=np.complex64)
    monkeypatch.setattr(psd, "_WORK_ELEMENTS", 7 * 2 * 600)  # blocks of 7 modes: a ragged last block
    freqs, ragged = psd.welch_psd(x, 64, dtype=np.complex64)
    # the FFT works in complex64: only its rounding may differ with the stack shape
    np.testing.assert_allclose(per_mode, one_block, rtol=1e-5)
    np.testing.assert_allclose(ragged, one_block, rtol=1e-5)
    # and the blocks still estimate the variance of each (mean-removed) series
    np.testing.assert_allclose(one_block.sum(axis=0), np.var(x, axis=0), rtol=0.2)
    assert freqs.shape == (64,)
