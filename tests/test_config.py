"""The generator config: defaults, overrides, and one-line errors for every bad key or value."""

import pytest

from hrftc_gen.symbolic.config import GeneratorConfig, config_from_dict, load_config
from hrftc_gen.errors import InputError


def test_no_file_means_table1_and_one_millisecond():
    config = load_config(None)
    assert config == GeneratorConfig()
    assert config.parameters.b10 == 0.7741
    assert config.discretisation.Te == 1e-3


def test_file_overrides_parameters_and_discretisation(tmp_path):
    path = tmp_path / "arm.toml"
    path.write_text("[parameters]\nb10 = 0.8\n[discretisation]\nTe = 0.002\nsubsteps = 2\n")
    config = load_config(path)
    assert config.parameters.b10 == 0.8 and config.parameters.b15 == 0.7218
    assert config.discretisation.Te == 0.002 and config.discretisation.substeps == 2
    assert config.sha256() != GeneratorConfig().sha256()


@pytest.mark.parametrize("data, fragment", [
    ({"paramters": {}}, "unknown key 'paramters'"),
    ({"parameters": {"b18": 1.0}}, "unknown key 'parameters.b18'"),
    ({"parameters": {"b3": "0.1"}}, "parameters.b3: expected a finite number >= -1000, <= 1000, got '0.1'"),
    ({"parameters": {"b3": True}}, "parameters.b3: expected a finite number >= -1000"),
    ({"parameters": {"b3": float("nan")}}, "parameters.b3: expected a finite number >= -1000"),
    ({"parameters": 3}, "parameters must be a table"),
    ({"discretisation": {"Te": 0}}, "discretisation.Te: expected a finite number >= 0.0001, <= 0.01"),
    ({"discretisation": {"Te": -1e-3}}, "discretisation.Te"),
    ({"discretisation": {"substeps": 1.5}}, "discretisation.substeps: expected an integer in 1..100"),
    ({"discretisation": {"dt": 1e-3}}, "unknown key 'discretisation.dt' (expected one of: Te, substeps)"),
    ({"parameters": {"b16": -1.0}}, "mass matrix D(θ) is invertible"),
    ({"filter": {"integrator": "rk45"}},
     "filter.integrator: expected one of 'euler', 'heun', 'rk4', got 'rk45'"),
    ({"filter": {"covariance_integrator": "exact"}},
     "filter.covariance_integrator: expected one of 'euler', 'heun', 'rk4', got 'exact'"),
])
def test_bad_config_is_one_line_naming_the_key(data, fragment):
    with pytest.raises(InputError) as error:
        config_from_dict(data, "my.toml")
    message = str(error.value)
    assert fragment in message
    assert message.startswith("my.toml: ")
    assert "\n" not in message


def test_malformed_or_missing_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[parameters\nb1 = ")
    with pytest.raises(InputError, match="not valid TOML"):
        load_config(bad)
    with pytest.raises(InputError, match="no such file"):
        load_config(tmp_path / "missing.toml")
