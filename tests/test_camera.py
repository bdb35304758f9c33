"""Far-field camera: flat wavefront, Maréchal regime, stacking, radial profile."""

import numpy as np
import pytest

from bench_sim.bench import fine_pupil_mask
from bench_sim.camera import CameraError, FarFieldCamera, marechal_strehl


def _pupil(shape="circular"):
    return fine_pupil_mask(16, 4, 14, shape)


@pytest.mark.parametrize("shape", ["square", "circular"])
def test_flat_phase_gives_strehl_one(shape):
    cam = FarFieldCamera(_pupil(shape), 600.0)
    cam.expose(np.full(cam.pupil.shape, 123.0))  # piston is invisible
    assert cam.strehl_peak() == pytest.approx(1.0, abs=1e-6)
    assert cam.strehl_marechal() == pytest.approx(1.0, abs=1e-12)
    r, prof = cam.profile()
    assert r[0] == pytest.approx(0.0) and prof[0] == pytest.approx(1.0, abs=1e-6)
    assert np.all(np.diff(prof[:3]) < 0)


def test_small_aberration_matches_marechal():
    rng = np.random.default_rng(0)
    pupil = _pupil()
    ph = rng.standard_normal(pupil.shape)
    cam = FarFieldCamera(pupil, 600.0)
    ph *= 25.0 / cam.pupil_rms(ph)            # 25 nm at 600 nm: Strehl ~ 0.93
    cam.expose(ph)
    expected = float(np.exp(-(2 * np.pi * 25.0 / 600.0) ** 2))
    assert cam.strehl_marechal() == pytest.approx(expected, rel=1e-9)
    assert cam.strehl_peak() == pytest.approx(expected, abs=0.01)


def test_tilt_moves_the_peak_not_the_strehl():
    pupil = _pupil("square")
    m = pupil.shape[0]
    x = np.arange(m)[None, :] * np.ones((m, 1))
    cam = FarFieldCamera(pupil, 600.0, padding=4)
    cam.expose(600.0 * 2.0 * x / (m - 1))  # two waves of tilt across the pupil
    img = cam.stacked_psf
    assert cam.strehl_peak() > 0.9
    assert np.unravel_index(np.argmax(img), img.shape) != (cam.size // 2, cam.size // 2)


def test_stack_averages_and_ncp_counts():
    pupil = _pupil()
    ncp = np.zeros(pupil.shape)
    ncp[:, : pupil.shape[1] // 2] = 30.0
    cam = FarFieldCamera(pupil, 600.0, non_common_path_nm=ncp)
    cam.expose(np.zeros(pupil.shape))
    cam.expose(np.zeros(pupil.shape))
    assert cam.exposures == 2
    assert cam.rms_nm() == pytest.approx(cam.pupil_rms(np.zeros(pupil.shape)))
    assert cam.strehl_marechal() == pytest.approx(float(marechal_strehl(cam.rms_nm(), 600.0)))
    assert cam.strehl_peak() < 1.0
    cam.reset()
    with pytest.raises(CameraError, match="no exposure"):
        cam.strehl_peak()


def test_bad_input():
    with pytest.raises(CameraError, match="wavelength"):
        FarFieldCamera(_pupil(), 0.0)
    with pytest.raises(CameraError, match="empty"):
        FarFieldCamera(np.zeros((8, 8)), 500.0)
    cam = FarFieldCamera(_pupil(), 500.0)
    with pytest.raises(CameraError, match="shape"):
        cam.psf(np.zeros((3, 3)))
