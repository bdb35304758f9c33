"""The assembled bench: delay, calibration, reproducibility, truth, scenario validation, speed."""

from pathlib import Path

import numpy as np
import pytest

from services.assembly import build_bench
from bench_sim.mirrors import fried_slopes
from pfc_core.aperture import masked_rms
from services.config import ConfigError, load_config, load_config_text

ROOT = Path(__file__).resolve().parents[1]

QUIET = "[bench.atmosphere]\nenabled=false\n[bench.wfs]\nnoise_rms_nm=0.0\noversampling=2\n"


@pytest.mark.parametrize("delay", [1, 2, 3])
def test_command_appears_exactly_delay_frames_later(delay):
    cfg = load_config_text(f"[system]\ndelay_frames={delay}\n" + QUIET, "delay")
    b = build_bench(cfg, camera=False)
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
    b = build_bench(load_config_text(QUIET, "quiet"), camera=False)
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
    b = build_bench(cfg, camera=False)
    rms = []
    for _ in range(150):
        rms.append(b.wfs_measured_rms(*b.measure()))
        b.advance()
    assert np.sqrt(np.mean(np.square(rms))) == pytest.approx(10.0, rel=0.05)


def test_total_calibration_with_plate_still_and_reproducibility():
    text = "[[bench.atmosphere.layers]]\nvelocity_subap_per_frame=[0.0, 0.0]\n[bench.wfs]\noversampling=2\n"
    b = build_bench(load_config_text(text, "still"), camera=False)
    assert b.wfs_measured_rms(*b.open_loop_slopes()) == pytest.approx(180.0, rel=1e-9)
    a1 = b.measure()
    np.testing.assert_array_equal(a1[0], b.measure()[0])  # same frame, same reading
    b.advance()
    a2 = b.measure()
    assert not np.array_equal(a1[0], a2[0])               # fresh noise each frame
    b.reset()
    np.testing.assert_array_equal(a1[0], b.measure()[0])
    b2 = build_bench(load_config_text(text, "still"), camera=False)
    np.testing.assert_array_equal(a1[0], b2.measure()[0])


def test_true_residual_contains_what_the_wfs_cannot_see():
    """With the tweeter set to the phase at the corners, the WFS sees little but fitting error remains."""
    cfg = load_config_text("[bench.wfs]\nnoise_rms_nm=0.0\noversampling=4\n[system]\ndelay_frames=1\n"
                           "[[bench.atmosphere.layers]]\nvelocity_subap_per_frame=[0.0, 0.0]\n", "fit")
    b = build_bench(cfg, camera=False)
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
    b = build_bench(cfg, camera=True)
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


SMALL = ("[system]\ngrid_size=16\npupil_diameter_subap=14\npupil_shape='circular'\ndelay_frames=2\n"
         "[bench.atmosphere]\nplate_length_subap=40\n[[bench.atmosphere.layers]]\n"
         "velocity_subap_per_frame=[0.25, 0.0]\n[bench.wfs]\noversampling=2\n"
         "[bench.dm.tweeter]\nstroke_nm=60.0\n[bench.dm.woofer]\nstroke_nm=150.0\n[bench.dm.tip_tilt]\nstroke_nm=100.0\n")


def _forward_model(b, frame, w, t, p):
    """The straightforward WFS frame: plates gathered per frame, mirrors' slopes from the SH of the
    woofer's fine surface, fried_slopes of the tweeter and the plane, noise of the frame."""
    ax = sum(np.stack(plate.slopes(frame)) for plate in b.atmosphere.layers)
    mx = np.stack(b.wfs.slopes(b.woofer.surface(w), masked=False)) + np.stack(fried_slopes(t))
    mx += np.asarray(p, dtype=float)[:, None, None]
    return (ax - mx) * b.aperture + np.stack(b.noise.frame(frame))


def test_frames_equal_the_straightforward_forward_model():
    """measure() and the free-running split (open_loop_measurement - mirror_slopes) against the
    forward model over 200 frames, commands taken a frame late, with clipping and the delay."""
    b = build_bench(load_config_text(SMALL, "small"), camera=False)
    assert b.atmosphere.table_frames == 160
    rng = np.random.default_rng(8)
    n_act = b.woofer.n_actuators
    history, clips = [], {"woofer": 0, "tweeter": 0, "tip_tilt": 0}
    out = np.empty((2, 16, 16))
    mirrors = np.empty((2, 16, 16))
    zero = (np.zeros(n_act), np.zeros((16, 16)), np.zeros(2))
    for n in range(200):
        w, t, p = history[n - 2] if n >= 2 else zero  # in force: the commands of frame n - D
        expected = _forward_model(b, n, w, t, p)
        np.testing.assert_allclose(np.stack(b.measure()), expected, atol=1e-9)
        ox, oy = b.open_loop_measurement(n, out=out)
        mx, my = b.mirror_slopes(out=mirrors)
        np.testing.assert_allclose(out - mirrors, expected, atol=1e-9)
        np.testing.assert_allclose(np.stack(b.open_loop_measurement(n)), out, atol=0)
        raw = (rng.normal(size=n_act) * 100, (rng.normal(size=(16, 16)) * 25).astype(np.float32),
               rng.normal(size=2) * 60)
        for key, c, mirror in zip(clips, raw, (b.woofer, b.tweeter, b.tip_tilt)):
            clips[key] += int(np.count_nonzero(np.abs(np.asarray(c, float)) > mirror.stroke_nm))
        history.append(tuple(np.clip(np.asarray(c, float), -m.stroke_nm, m.stroke_nm)
                             for c, m in zip(raw, (b.woofer, b.tweeter, b.tip_tilt))))
        b.advance()
        b.apply(*raw, frame=n)  # the free-running bench takes frame n's commands during n + 1
    assert b.clip_counts == clips and min(clips.values()) > 0


def test_newer_commands_replace_pending_ones_and_buffers_are_reused_safely():
    b = build_bench(load_config_text("[system]\ndelay_frames=3\n" + QUIET, "delay3"), camera=False)
    n_act = b.woofer.n_actuators
    rng = np.random.default_rng(9)
    cmds = [rng.standard_normal((36, 36)) * 10 for _ in range(6)]
    w = np.zeros(n_act)
    seen = {}
    for frame in range(12):
        if frame < 4:
            b.apply(w, cmds[frame], frame=frame)
            if frame == 1:
                b.apply(w, cmds[4], frame=frame)  # replaces frame 1's first command (same landing frame)
            if frame == 3:
                b.apply(w, cmds[5], frame=1)      # late: lands next frame, replacing frames 2 and 3's
        seen[frame] = -np.stack(b.measure())
        b.advance()
    fried = [np.stack(fried_slopes(c)) for c in cmds]
    for frame in range(3):
        np.testing.assert_array_equal(seen[frame], 0.0)
    np.testing.assert_allclose(seen[3], fried[0], atol=1e-9)
    # frame 1's replacement (for frame 4) and frames 2 and 3's commands were replaced by the late one
    for frame in range(4, 12):
        np.testing.assert_allclose(seen[frame], fried[5], atol=1e-9)
    assert len(b._pending) == 0


def test_noise_is_the_frames_own_whatever_the_call_order():
    cfg = load_config_text(SMALL, "small")
    a, b = build_bench(cfg, camera=False), build_bench(cfg, camera=False, open_loop_table_max_bytes=0)
    assert a.atmosphere.table_frames == 160 and b.atmosphere.table_frames is None
    forward = [np.stack(a.open_loop_measurement(f)) for f in range(5)]
    backward = [np.stack(b.open_loop_measurement(f)) for f in range(4, -1, -1)][::-1]
    np.testing.assert_allclose(forward, backward, atol=1e-9)   # table vs per-frame gather, same noise
    for f in range(5):
        np.testing.assert_allclose(np.stack(a.measure()), forward[f], atol=1e-12)
        a.advance()
    off = ~a.aperture
    assert np.all(np.stack(forward)[..., off] == 0)


def test_paper_bench_tables_fit_in_memory():
    b = build_bench(load_config(ROOT / "configs/paper.toml"), camera=False)
    assert b.atmosphere.table_frames == 640                      # 160 subap at 0.25 subap/frame
    assert b.atmosphere.table_nbytes == 640 * 2 * 36 * 36 * 8    # 13 MB
    assert b.noise.nbytes == 2048 * 2 * 36 * 36 * 4              # 21 MB
