"""services.assembly: config -> reconstructor, mirrors, controllers, coefficient sets, FastLoop."""

import numpy as np
import pytest

from pfc_core.coefficients import CoefficientError, WindLayer
from pfc_core.controllers import LeakyIntegrator, PredictiveController
from pfc_core.fourier import FourierGrid
from pfc_core.loop import FastLoop
from services import assembly
from services.config import LayerConfig, PfcConfig


def cfg_of(**sections) -> PfcConfig:
    base = {"system": {"grid_size": 16, "pupil_diameter_subap": 16.0}}
    for k, v in sections.items():
        base.setdefault(k, {}).update(v)
    return PfcConfig.model_validate(base)


@pytest.fixture(scope="module")
def cfg():
    return cfg_of(
        bench={"atmosphere": {"layers": [{"velocity_subap_per_frame": (0.25, 0.0), "power_fraction": 1.0}],
                              "total_rms_nm": 150.0},
               "wfs": {"noise_rms_nm": 8.0},
               "dm": {"woofer": {"leak": 0.98, "stroke_nm": 1500.0}, "tweeter": {"leak": 0.993, "stroke_nm": 400.0}}},
        controller={"integrator": {"gain": 0.3, "leak": 0.97}},
    )


def test_reconstructor_follows_the_system_section(cfg):
    ftr = assembly.build_reconstructor(cfg)
    assert ftr.n == 16 and ftr.geometry == "mod-hud" and ftr.tip_tilt
    assert ftr.aperture is None  # a square pupil filling the grid is periodic
    circ = cfg_of(system={"grid_size": 20, "pupil_diameter_subap": 16.0, "pupil_shape": "circular",
                          "reconstructor": "fried"})
    f2 = assembly.build_reconstructor(circ)
    assert f2.geometry == "fried" and f2.slope_management
    assert f2.aperture.sum() == assembly.build_aperture(circ).sum() < 20 * 20


def test_mirrors_follow_the_dm_section(cfg):
    chain = assembly.build_dm_chain(cfg)
    assert chain.woofer_leak == 0.98 and chain.tweeter_leak == 0.993
    assert chain._woofer.stroke == 1500.0 and chain._tweeter.stroke == 400.0
    assert chain.woofer.n_actuators == 16 and chain.woofer.pitch_subap == pytest.approx(4.0)


def test_integrator_from_config(cfg):
    ctrl = assembly.build_controller(cfg, "integrator")
    assert isinstance(ctrl, LeakyIntegrator)
    assert ctrl.gain == 0.3 and ctrl.leak == 0.97 and ctrl.delay_frames == 2
    ftr = assembly.build_reconstructor(cfg)
    np.testing.assert_array_equal(ctrl.controlled, ftr.controlled)  # waffle and piston left alone


def test_known_wind_coefficients_use_the_real_plant(cfg):
    cs = assembly.known_wind_coefficients(cfg)
    assert cs.kind == "pfc" and cs.n == 16 and cs.delay_frames == 2
    grid = FourierGrid(16)
    # layer 1 rotates mode (4, 0) by -4 * 0.25 / 16 cycles/frame (the project's sign)
    a = grid.mode(cs.alphas[1], 4, 0)
    assert np.angle(a) / (2 * np.pi) == pytest.approx(-4 * 0.25 / 16)
    assert abs(a) == pytest.approx(cfg.controller.lqg.layer_alpha_magnitude)
    ftr = assembly.build_reconstructor(cfg)
    np.testing.assert_allclose(cs.measurement_gain, ftr.transfer("fried").real)
    v, noise = assembly.mode_priors(cfg)
    assert grid.rms_from_modes(np.sqrt(v)) == pytest.approx(150.0)
    # the noise model gives back the configured WFS phase noise
    s = ftr.slope_noise_for_phase_rms(8.0)
    np.testing.assert_allclose(noise[ftr.controlled], ftr.noise_variance_per_mode(s)[ftr.controlled])
    assert ftr.phase_noise_rms(s) == pytest.approx(8.0)
    # other delay, explicit layers
    cs3 = assembly.known_wind_coefficients(cfg, layers=[LayerConfig(velocity_subap_per_frame=(0.0, 0.5))],
                                           delay_frames=3, version=7)
    assert cs3.delay_frames == 3 and cs3.version == 7
    assert np.angle(grid.mode(cs3.alphas[1], 0, 2)) / (2 * np.pi) == pytest.approx(-2 * 0.5 / 16)
    assert abs(grid.mode(cs3.alphas[1], 0, 2)) == pytest.approx(cfg.controller.lqg.layer_alpha_magnitude)
    # a WindLayer is taken as it is (its own |alpha|); anything else is refused
    cs4 = assembly.known_wind_coefficients(cfg, layers=[WindLayer((0.0, 0.5), 1.0, 0.99)], delay_frames=3)
    assert abs(grid.mode(cs4.alphas[1], 0, 2)) == pytest.approx(0.99)
    for bad in (((0.0, 0.5), 1.0), {"velocity_subap_per_frame": (0.0, 0.5)}):
        with pytest.raises(assembly.AssemblyError, match="WindLayer or a config LayerConfig"):
            assembly.known_wind_coefficients(cfg, layers=[bad])


def test_known_wind_prefers_the_configured_known_wind(cfg):
    c = cfg.model_copy(update={"controller": cfg.controller.model_copy(update={
        "lqg": cfg.controller.lqg.model_copy(update={"known_wind": [
            type(cfg.bench.atmosphere.layers[0])(velocity_subap_per_frame=(0.0, 0.25), power_fraction=1.0)]})})})
    cs = assembly.known_wind_coefficients(c)
    assert cs.wind_layers[0].velocity_subap_per_frame == (0.0, 0.25)


@pytest.mark.parametrize("kind", ["dc-lqg", "pfc"])
def test_predictive_controllers(cfg, kind):
    ctrl = assembly.build_controller(cfg, kind)
    assert isinstance(ctrl, PredictiveController) and ctrl.kind == kind
    assert ctrl.is_stable()
    n_layers = 1 if kind == "dc-lqg" else 2
    assert ctrl.coefficients.alphas.shape == (n_layers, 16, 9)


def test_controller_errors(cfg):
    with pytest.raises(assembly.AssemblyError, match="unknown controller"):
        assembly.build_controller(cfg, "lqr")
    cs = assembly.known_wind_coefficients(cfg)
    with pytest.raises(assembly.AssemblyError, match="kind"):
        assembly.build_controller(cfg, "dc-lqg", coefficients=cs)
    with pytest.raises(assembly.AssemblyError, match="no coefficient"):
        assembly.build_controller(cfg, "integrator", coefficients=cs)
    other_delay = assembly.known_wind_coefficients(cfg, delay_frames=1)
    with pytest.raises(CoefficientError):
        assembly.build_controller(cfg, "pfc", coefficients=other_delay)
    with pytest.raises(assembly.AssemblyError, match="PfcConfig"):
        assembly.build_reconstructor({"system": {}})


def test_build_fast_loop(cfg):
    loop = assembly.build_fast_loop(cfg)
    assert isinstance(loop, FastLoop) and loop.controller.kind == "integrator"  # controller.initial
    tt = cfg.bench.dm.tip_tilt
    assert loop.tip_tilt and (loop.tip_tilt_gain, loop.tip_tilt_leak) == (tt.gain, tt.leak)
    assert loop.tip_tilt_mirror  # default: the bench's tip/tilt mirror takes the tilt
    assert not assembly.build_fast_loop(cfg, tip_tilt_mirror=False).tip_tilt_mirror
    cs = assembly.known_wind_coefficients(cfg, version=3)
    loop2 = assembly.build_fast_loop(cfg, "pfc", cs)
    assert loop2.controller.coefficients is cs
    ready = assembly.build_controller(cfg, "dc-lqg")
    assert assembly.build_fast_loop(cfg, ready).controller is ready
    with pytest.raises(assembly.AssemblyError):
        assembly.build_fast_loop(cfg, ready, cs)
    # it runs: zero slopes give zero commands
    out = loop2.step(np.zeros((16, 16)), np.zeros((16, 16)))
    assert not out.tweeter_command.any() and not out.woofer_command.any()
