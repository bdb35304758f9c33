"""`pfc export aot`: a recording written as AOT FITS and read back with aotpy, field by field."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO

aotpy = pytest.importorskip("aotpy")

N = 8
CFG = {
    "system": {"grid_size": N, "pupil_diameter_subap": 6.0, "pupil_shape": "circular", "delay_frames": 2,
               "frame_rate_hz": 800.0},
    "bench": {"dm": {"woofer": {"actuators_across": 3, "stroke_nm": 1500.0}}},
}


@pytest.fixture
def recording(tmp_path):
    from services.config import dump_config_toml
    from services.recording import RecordingWriter

    rng = np.random.default_rng(3)
    t = 120
    frames = np.arange(t) + 1000
    res_frames = np.delete(frames, [10, 11, 50])  # a recording with gaps keeps its own frame numbers
    data = {
        "residual": (res_frames, rng.standard_normal((res_frames.size, N, N // 2 + 1))
                     + 1j * rng.standard_normal((res_frames.size, N, N // 2 + 1))),
        "wfs_slopes": (frames, rng.standard_normal((t, 2, N, N))),
        "dm_commands.woofer": (frames, rng.standard_normal((t, 9)) * 100),
        "dm_commands.tweeter": (frames, rng.standard_normal((t, N, N)) * 50),
        "dm_commands.tip_tilt": (frames, rng.standard_normal((t, 2)) * 5),
    }
    path = tmp_path / "r.h5"
    decl = {k: (v[1].shape[1:], np.complex64 if k == "residual" else np.float32) for k, v in data.items()}
    with RecordingWriter(path, dump_config_toml(CFG), "pfc-rtc test", decl, chunk_frames=32, swmr=True) as w:
        for k, (f, a) in data.items():
            w.append_block(k, f, a)
    return path, {k: (f, a.astype(decl[k][1])) for k, (f, a) in data.items()}


def test_aot_file_holds_the_system_and_the_recorded_series(recording, tmp_path):
    from pfc_core.aperture import pupil_mask

    path, data = recording
    out = tmp_path / "r.fits"
    r = subprocess.run([sys.executable, "-m", "services.cli", "export", "aot", str(path), str(out)],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    s = aotpy.AOSystem.read_from_file(out)
    assert s.ao_mode == "SCAO"

    (wfs,) = s.wavefront_sensors
    assert isinstance(wfs, aotpy.ShackHartmann)
    ap = pupil_mask(N, 6.0, "circular")
    mask = wfs.subaperture_mask.data
    assert mask.shape == (N, N) and wfs.n_valid_subapertures == int(ap.sum())
    np.testing.assert_array_equal(mask >= 0, ap)
    np.testing.assert_array_equal(mask[ap], np.arange(ap.sum()))  # valid subapertures numbered row by row
    f_sl, sl = data["wfs_slopes"]
    meas = wfs.measurements.data
    assert meas.shape == (f_sl.size, 2, ap.sum())
    np.testing.assert_array_equal(meas, sl[:, :, ap])  # x then y, valid subapertures in mask order
    np.testing.assert_array_equal(wfs.measurements.time.frame_numbers, f_sl)

    by_uid = {c.uid: c for c in s.wavefront_correctors}
    assert set(by_uid) == {"woofer", "tweeter", "tip-tilt"}
    assert isinstance(by_uid["tip-tilt"], aotpy.TipTiltMirror)
    assert by_uid["woofer"].n_valid_actuators == 9 and by_uid["tweeter"].n_valid_actuators == N * N
    assert by_uid["woofer"].stroke == pytest.approx(1500e-9)

    loops = {lp.commanded_corrector.uid: lp for lp in s.loops}
    for uid, stream in (("woofer", "dm_commands.woofer"), ("tweeter", "dm_commands.tweeter"),
                        ("tip-tilt", "dm_commands.tip_tilt")):
        lp = loops[uid]
        assert lp.framerate == pytest.approx(800.0) and lp.delay == pytest.approx(2.0)
        assert lp.input_sensor.uid == "wfs"
        f, a = data[stream]
        np.testing.assert_allclose(lp.commands.data, a.reshape(a.shape[0], -1) * 1e-9, rtol=1e-6)  # nm -> m
        np.testing.assert_array_equal(lp.commands.time.frame_numbers, f)
    f_res, res = data["residual"]
    mc = loops["tweeter"].modal_coefficients
    m = N * (N // 2 + 1)
    assert mc.data.shape == (f_res.size, 2 * m)
    np.testing.assert_array_equal(mc.data[:, :m] + 1j * mc.data[:, m:], res.reshape(f_res.size, -1))
    np.testing.assert_array_equal(mc.time.frame_numbers, f_res)
    assert '"grid_size":8' in s.config


def test_existing_output_is_not_overwritten_unless_asked(recording, tmp_path):
    from services.aot_export import export_aot

    path, _ = recording
    out = tmp_path / "x.fits"
    out.write_bytes(b"keep")
    with pytest.raises(FileExistsError):
        export_aot(path, out)
    assert out.read_bytes() == b"keep"
    export_aot(path, out, overwrite=True)
    assert aotpy.AOSystem.read_from_file(out).loops
