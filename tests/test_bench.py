"""The assembled bench: delay, calibration, reproducibility, truth, scenario validation, speed."""

from pathlib import Path

import numpy as np
import pytest

from bench_sim.bench import Bench
from bench_sim.mirrors import fried_slopes
from pfc_core.aperture import masked_rms
from services.config import ConfigError, load_config, load_config_text

ROOT = Path(__file__).resolve().parents[1]

QUIET = "[bench.atmosphere]\nenabled=false\n[bench.wfs]\nnoise_rms_nm=0.0\noversampling=2\n"


@pytest.mark.parametrize("delay", [1, 2, 3])
def test_command_appears_exactly_delay_frames_later(delay):
    cfg = load_config_text(f"[system]\ndelay_frames={delay}\n" + QUIET, "delay")
    b = Bench(cfg, camera=False)
    rng = np.random.default_rng(0)
    cmd = rng.standard_normal((36, 36)) * 20
    woof = np.zeros(b.woofer.n_actuators)
    seen = []
    for frame in range(delay + 3):
        sx, sy = b.measure()
        seen.append(np.abs(sx).max() + np.abs(sy).max())
        if frame == 0:
            b.apply(woof, cmd)
        else:
            b.apply(woof, cmd if frame < 2 else np.zeros((36, 36)))
        b.advance()
        if b.frame == delay:
            fx, fy = fried_slopes(cmd)
            sx, sy = b.measure()
            np.testing.assert_allclose(sx, -fx, atol=1e-9)
            np.testing.assert_allclose(sy, -fy, atol=1e-9)
    assert all(s == 0 for s in seen[:delay])
    assert seen[delay] > 0


def test_woofer_command_is_seen_through_its_slope_response():
    b = Bench(load_config_text(QUIET, "quiet"), camera=False)
    w = np.zeros(b.woofer.n_actuators)
    w[5] = 100.0
    b.apply(w, np.zeros((36, 36)))
    b.advance()
    b.advance()
    sx, sy = b.measure()
    wx, wy = b.wfs.slopes(b.woofer.surface(w))
    np.testing.assert_allclose(sx, -wx, atol=1e-9)
    np.testing.assert_allclose(sy, -wy, atol=1e-9)
    np.testing.assert_allclose(b.true_residual_phase(), -b.woofer.surface(w) * b.fine_pupil, atol=1e-9)


@pytest.mark.parametrize("scenario", ["configs/paper.toml", "configs/circular48.toml"])
def test_noise_calibration_gives_configured_rms(scenario):
    cfg = load_config(ROOT / scenario)
    text = (ROOT / scenario).read_text().replace("[bench.atmosphere]", "[bench.atmosphere]\nenabled = false")
    text = text.replace("seed = 2", "seed = 77")  # draws independent of the calibration's
    cfg = load_config_text(text, scenario)
    b = Bench(cfg, camera=False)
    rms = []
    for _ in range(150):
        rms.append(b.wfs_measured_rms(*b.measure()))
        b.advance()
    assert np.sqrt(np.mean(np.square(rms))) == pytest.approx(10.0, rel=0.05)


def test_total_calibration_with_plate_still_and_reproducibility():
    text = "[[bench.atmosphere.layers]]\nvelocity_subap_per_frame=[0.0, 0.0]\n[bench.wfs]\noversampling=2\n"
    b = Bench(load_config_text(text, "still"), camera=False)
    assert b.wfs_measured_rms(*b.open_loop_slopes()) == pytest.approx(180.0, rel=1e-9)
    a1 = b.measure()
    np.testing.assert_array_equal(a1[0], b.measure()[0])  # same frame, same reading
    b.advance()
    a2 = b.measure()
    assert not np.array_equal(a1[0], a2[0])               # fresh noise each frame
    b.reset()
    np.testing.assert_array_equal(a1[0], b.measure()[0])
    b2 = Bench(load_config_text(text, "still"), camera=False)
    np.testing.assert_array_equal(a1[0], b2.measure()[0])


def test_true_residual_contains_what_the_wfs_cannot_see():
    """With the tweeter set to the phase at the corners, the WFS sees little but fitting error remains."""
    cfg = load_config_text("[bench.wfs]\nnoise_rms_nm=0.0\noversampling=4\n[system]\ndelay_frames=1\n"
                           "[[bench.atmosphere.layers]]\nvelocity_subap_per_frame=[0.0, 0.0]\n", "fit")
    b = Bench(cfg, camera=False)
    atm = b.atmosphere_phase()
    np.testing.assert_allclose(b.true_residual_phase(), atm * b.fine_pupil)
    corners = atm[::4, ::4][:36, :36]
    w = b.woofer_model.fit(corners)
    b.apply(w, corners - b.woofer_model.surface_on_grid(w))
    b.advance()
    true = b.true_residual_rms()
    wfs = b.wfs_measured_rms(*b.measure())
    assert true > 5.0 and wfs < true        # fitting/aliasing: invisible in part to the WFS
    assert true < masked_rms(atm, b.fine_pupil) / 2


def test_camera_hook_exposes_every_stack_interval():
    cfg = load_config_text("[bench.camera]\nstack_every_frames=5\n" + QUIET, "cam")
    b = Bench(cfg, camera=True)
    for _ in range(12):
        b.measure()
        b.advance()
    assert b.camera.exposures == 3  # frames 0, 5, 10
    assert b.camera.strehl_peak() == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize(
    "text, field",
    [
        ("[bench.atmosphere]\ntotal_rms=1\n", "bench.atmosphere.total_rms"),
        ("[bench.wfs]\nnoise_rms_nm=-1\n", "bench.wfs.noise_rms_nm"),
        ("[system]\ngrid_size=36\npupil_diameter_subap=40\n", "pupil_diameter_subap"),
        ("[bench.camera]\nwavelength_nm=0\n", "bench.camera.wavelength_nm"),
        ("[[bench.atmosphere.layers]]\npower_fraction=0.4\n", "power_fraction"),
        ("[bench.dm.tweeter]\nstroke_nm=-5\n", "bench.dm.tweeter.stroke_nm"),
        ("[bench.atmosphere]\nboundary='bounce'\n", "bench.atmosphere.boundary"),
    ],
)
def test_bad_scenarios_fail_naming_the_field(text, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        load_config_text(text, "bad.toml")


def test_shipped_scenarios_load():
    paper = load_config(ROOT / "configs/paper.toml")
    assert paper.system.grid_size == 36 and paper.system.pupil_diameter_subap == 36
    assert paper.bench.atmosphere.layers[0].velocity_subap_per_frame == (0.25, 0.0)
    assert paper.system.delay_frames == 2 and paper.bench.camera.stack_every_frames == 50
    circ = load_config(ROOT / "configs/circular48.toml")
    assert circ.system.grid_size == 48 and circ.system.pupil_shape == "circular"
