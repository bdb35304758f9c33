"""The configuration tree: every shipped scenario loads, round-trips through TOML, and bad files name the field."""

from pathlib import Path

import pytest

from services.config import ConfigError, PfcConfig, dump_config_toml, load_config, load_config_text

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.toml"))


@pytest.mark.parametrize("path", CONFIGS, ids=[p.name for p in CONFIGS])
def test_shipped_scenarios_load_and_round_trip(path):
    cfg = load_config(path)
    assert load_config_text(dump_config_toml(cfg)) == cfg


@pytest.mark.parametrize(
    "text, field",
    [
        ("[bench.wfs]\nnoise_rms_nm = -1.0\n", "bench.wfs.noise_rms_nm"),
        ("[system]\ngrid_size = 36\npupil_diameter_subap = 40.0\n", "system"),
        ("[bench.atmosphere]\nwind = 3\n", "bench.atmosphere.wind"),
        ("[controller.integrator]\ngain = 'fast'\n", "controller.integrator.gain"),
    ],
)
def test_bad_values_fail_naming_the_field(text, field):
    with pytest.raises(ConfigError) as err:
        load_config_text(text, "bad.toml")
    assert field in str(err.value) and "bad.toml" in str(err.value)


def test_not_toml_and_missing_file_are_clear_errors(tmp_path):
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config_text("[system\n")
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.toml")
    assert load_config(None) == PfcConfig()
