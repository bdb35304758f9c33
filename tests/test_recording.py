"""The HDF5 recording format: round trip, alignment by frame number, validation."""

from __future__ import annotations

import numpy as np
import pytest

from services.recording import RecordingError, RecordingWriter, open_recording

TOML = '[system]\ngrid_size = 16\npupil_diameter_subap = 16.0\n'


def _writer(path, chunk=4, **kw):
    streams = {
        "residual": ((16, 9), np.complex64, {"units": "nm (unnormalised rfft2)"}),
        "rms": ((2,), np.float32, {"layout": "wfs_nm, true_nm"}),
    }
    return RecordingWriter(path, TOML, "9.9.9", streams, chunk_frames=chunk, **kw)


def test_round_trip_streams_config_and_frames(tmp_path):
    rng = np.random.default_rng(0)
    res = (rng.normal(size=(11, 16, 9)) + 1j * rng.normal(size=(11, 16, 9))).astype(np.complex64)
    rms = rng.normal(size=(5, 2)).astype(np.float32)
    path = tmp_path / "t.h5"
    with _writer(path, metadata={"scenario": "unit"}) as w:
        for i in range(11):  # 11 frames with chunk 4: two full chunks and a partial one
            w.append("residual", 100 + i, res[i])
        w.append_block("rms", [100, 102, 104, 106, 108], rms)  # decimated stream
        w.update_metadata(summary={"rms_nm": 1.5})
    rec = open_recording(path)
    assert rec.config_toml == TOML
    assert rec.config().system.grid_size == 16
    assert rec.software_version == "9.9.9"
    assert rec.metadata == {"scenario": "unit", "summary": {"rms_nm": 1.5}}
    fr, data = rec.stream("residual")
    np.testing.assert_array_equal(fr, np.arange(100, 111))
    np.testing.assert_array_equal(data, res)
    assert data.dtype == np.complex64
    fr2, d2 = rec.stream("rms")
    np.testing.assert_array_equal(fr2, [100, 102, 104, 106, 108])
    np.testing.assert_array_equal(d2, rms)
    assert rec.stream_attrs["rms"]["layout"] == "wfs_nm, true_nm"
    # aligned by frame number: frame 104 is row 4 of residual and row 2 of rms
    assert np.array_equal(data[np.searchsorted(fr, 104)], res[4])


def test_coefficients_by_version_round_trip(tmp_path):
    from pfc_core.coefficients import CoefficientSet
    from services.assembly import known_wind_coefficients
    from services.config import load_config_text

    cs = known_wind_coefficients(load_config_text(TOML), [((0.25, 0.0), 1.0)], version=7)
    path = tmp_path / "c.h5"
    with _writer(path) as w:
        w.add_coefficients(cs)
        w.add_coefficients(cs.with_version(8))
        w.add_coefficients(cs)  # same version again: kept once
        w.append("rms", 0, np.zeros(2))
    rec = open_recording(path)
    assert sorted(rec.coefficients) == [7, 8]
    c7 = rec.coefficients[7]
    assert isinstance(c7, CoefficientSet)
    np.testing.assert_array_equal(c7.alphas, cs.alphas)
    np.testing.assert_array_equal(c7.gains, cs.gains)
    assert c7.wind_layers == cs.wind_layers and c7.source == cs.source and c7.kind == cs.kind


def test_bad_usage_is_reported(tmp_path):
    w = _writer(tmp_path / "b.h5")
    w.append("rms", 5, np.zeros(2))
    with pytest.raises(RecordingError, match="not after frame 5"):
        w.append("rms", 5, np.zeros(2))
    with pytest.raises(RecordingError, match="shape"):
        w.append("rms", 6, np.zeros(3))
    with pytest.raises(RecordingError, match="unknown stream 'pol'"):
        w.append("pol", 6, np.zeros(2))
    w.close()
    with pytest.raises(RecordingError, match="no stream 'pol'"):
        open_recording(tmp_path / "b.h5", streams=["pol"])
    with pytest.raises(RecordingError, match="not found"):
        open_recording(tmp_path / "missing.h5")
