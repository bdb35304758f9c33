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
    from services.config import LayerConfig, load_config_text

    cs = known_wind_coefficients(load_config_text(TOML), [LayerConfig(velocity_subap_per_frame=(0.25, 0.0))], version=7)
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


# --------------------------------------------------------------------------- options, gaps, streaming
@pytest.mark.parametrize("compression", ["none", "lzf", "gzip"])
def test_single_precision_and_compression_round_trip(tmp_path, compression):
    from services.recording import RecordingWriter, iter_stream, open_recording, single_precision, stream_info

    from services.assembly import known_wind_coefficients
    from services.config import LayerConfig, load_config_text

    cs = known_wind_coefficients(load_config_text(TOML), [LayerConfig(velocity_subap_per_frame=(0.25, 0.0))], version=5)
    rng = np.random.default_rng(4)
    modes = (rng.standard_normal((300, 8, 5)) + 1j * rng.standard_normal((300, 8, 5)))  # complex128
    path = tmp_path / f"opt_{compression}.h5"
    frames = np.arange(300) * 2 + 7
    with RecordingWriter(path, TOML, "t", {"pol": ((8, 5), single_precision(modes.dtype))}, chunk_frames=64,
                         compression=compression, swmr=True, threaded=True) as w:
        w.append_block("pol", frames, modes)
        w.add_gap("pol", 1000, 3)
        w.add_coefficients(cs)  # SWMR: written at close
    rec = open_recording(path)
    assert rec.closed
    f, d = rec.stream("pol")
    assert d.dtype == np.complex64
    np.testing.assert_array_equal(f, frames)
    np.testing.assert_array_equal(d, modes.astype(np.complex64))  # lossless filters: exactly the cast values
    np.testing.assert_array_equal(rec.gaps["pol"], [[1000, 3]])
    assert set(rec.coefficients) == {5}
    np.testing.assert_array_equal(rec.coefficients[5].gains, cs.gains)
    info = stream_info(path, "pol")
    assert (info.n_frames, info.shape, info.dtype) == (300, (8, 5), np.complex64)
    blocks = list(iter_stream(path, "pol", block_frames=70, start=10, dtype=np.complex128))
    assert [b[1].shape[0] for b in blocks] == [70, 70, 70, 70, 10]
    np.testing.assert_array_equal(np.concatenate([b[0] for b in blocks]), frames[10:])
    np.testing.assert_array_equal(np.concatenate([b[1] for b in blocks]), d[10:])


@pytest.mark.parametrize("compression", ["none", "lzf", "gzip"])
@pytest.mark.parametrize("threaded", [False, True])
def test_partial_chunks_flushed_then_completed_read_back_exactly(tmp_path, compression, threaded):
    """A chunk flushed part-full and later completed is on disk whole, and readable at every flush."""
    import h5py

    rng = np.random.default_rng(9)
    modes = (rng.standard_normal((23, 8, 5)) + 1j * rng.standard_normal((23, 8, 5))).astype(np.complex64)
    path = tmp_path / f"partial_{compression}_{threaded}.h5"
    w = RecordingWriter(path, TOML, "t", {"pol": ((8, 5), np.complex64)}, chunk_frames=8,
                        compression=compression, swmr=True, threaded=threaded)
    # flushes at 3, 5 (same chunk twice), 8 (chunk boundary), 13, 13 again (nothing new) and the end
    for count in (3, 5, 8, 13, 13, 23):
        while w.rows["pol"] < count:
            i = w.rows["pol"]
            w.append("pol", 10 + 2 * i, modes[i])
        w.flush()
        if not threaded:  # inline writes: the file on disk has every row up to here
            with h5py.File(path, "r", swmr=True) as f:
                np.testing.assert_array_equal(f["telemetry/pol/data"][:], modes[:count])
                np.testing.assert_array_equal(f["telemetry/pol/frame"][:], 10 + 2 * np.arange(count))
    w.close()
    f, d = open_recording(path).stream("pol")
    np.testing.assert_array_equal(f, 10 + 2 * np.arange(23))
    np.testing.assert_array_equal(d, modes)


def test_failed_recording_file_says_why(tmp_path):
    from services.recording import open_recording, write_failed_recording

    p = write_failed_recording(tmp_path / "f.h5", TOML, "t", "no telemetry within 120 s")
    rec = open_recording(p)
    assert rec.streams == [] and rec.metadata["state"] == "failed"
    assert "no telemetry" in rec.metadata["error"]


def test_windid_streamed_input_gives_the_same_layers_as_the_whole_file(tmp_path):
    """`pfc windid`'s block reader vs loading the whole recording: identical layers."""
    from services.assembly import identify_and_design
    from services.cli_windid import load_pol
    from services.config import dump_config_toml, load_config_text
    from services.recording import RecordingWriter, open_recording

    n, t = 16, 1024
    rng = np.random.default_rng(11)
    fx, fy = np.fft.rfftfreq(n), np.fft.fftfreq(n)
    amp = (fx[None, :] ** 2 + fy[:, None] ** 2 + 1e-3) ** (-11 / 12)
    amp[0, 0] = 0
    spec = amp * (rng.standard_normal(amp.shape) + 1j * rng.standard_normal(amp.shape))
    spec *= 150.0 * n * n / np.sqrt(np.sum(np.abs(spec) ** 2))
    v = (0.3, -0.15)
    tt = np.arange(t)[:, None, None]
    pol = spec[None] * np.exp(-2j * np.pi * (fx[None, None, :] * v[0] + fy[None, :, None] * v[1]) * tt)
    pol = pol + 5.0 * n * (rng.standard_normal(pol.shape) + 1j * rng.standard_normal(pol.shape))
    text = dump_config_toml({"system": {"grid_size": n, "pupil_diameter_subap": float(n)},
                             "windid": {"segment_length": 128}})
    path = tmp_path / "wind.h5"
    with RecordingWriter(path, text, "t", {"pol": ((n, n // 2 + 1), np.complex64)}, swmr=True) as w:
        w.append_block("pol", np.arange(t), pol)
    cfg = load_config_text(text)
    whole = open_recording(path).data["pol"]
    streamed = load_pol(path, block_frames=100)
    np.testing.assert_array_equal(streamed, whole)
    r_whole, _, _ = identify_and_design(cfg, whole)
    r_stream, _, _ = identify_and_design(cfg, streamed)
    assert r_whole.found and len(r_whole.layers) >= 1
    assert np.linalg.norm(np.subtract(r_whole.layers[0].velocity_subap_per_frame, v)) < 0.05
    assert [L.velocity_subap_per_frame for L in r_stream.layers] == [L.velocity_subap_per_frame for L in r_whole.layers]
    assert [L.diagnostics.n_matched for L in r_stream.layers] == [L.diagnostics.n_matched for L in r_whole.layers]
    # the last-T selection streams only the tail
    np.testing.assert_array_equal(load_pol(path, frames=300, block_frames=64), whole[-300:])


def test_completeness_counts_each_streams_missing_frames_and_their_runs(tmp_path):
    from services.recording import recording_completeness

    path = tmp_path / "g.h5"
    with _writer(path) as w:
        for f in (0, 1, 2, 5, 6, 8, 9):  # 3-4 and 7 never came
            w.append("residual", f, np.zeros((16, 9), np.complex64))
        w.add_gap("residual", 3, 2)
        w.add_gap("residual", 7, 1)
        w.append("rms", 0, np.zeros(2))
        w.update_metadata(state="done")
    c = recording_completeness(path)
    assert (c.state, c.error) == ("done", "")
    assert c.rows == {"residual": 7, "rms": 1}
    assert c.frames_missing == {"residual": 3, "rms": 0} and c.gaps == {"residual": 2, "rms": 0}
    assert not c.complete
    whole = tmp_path / "w.h5"
    with _writer(whole) as w:
        w.append("rms", 0, np.zeros(2))
        w.update_metadata(state="done")
    assert recording_completeness(whole).complete


def test_completeness_of_a_failed_recording_and_of_one_whose_writer_died(tmp_path):
    import subprocess
    import sys

    from conftest import REPO
    from services.recording import recording_completeness, write_failed_recording

    failed = write_failed_recording(tmp_path / "f.h5", TOML, "9.9.9", "no space left on device")
    c = recording_completeness(failed)
    assert (c.state, c.error, c.rows) == ("failed", "no space left on device", {})
    assert not c.complete
    # a writer process that dies without closing (os._exit: no cleanup runs) after one flush
    died = tmp_path / "d.h5"
    code = (
        "import os, numpy as np\n"
        "from services.recording import RecordingWriter\n"
        f"w = RecordingWriter({str(died)!r}, '', '1', {{'rms': ((2,), np.float32, {{}})}}, chunk_frames=4, swmr=True)\n"
        "[w.append('rms', f, np.ones(2)) for f in range(8)]\n"
        "w.flush()\n"
        "os._exit(0)\n"
    )
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True, timeout=60)
    c = recording_completeness(died)
    assert c.state == "unclosed" and c.rows == {"rms": 8}
    with pytest.raises(RecordingError, match="not found"):
        recording_completeness(tmp_path / "none.h5")
