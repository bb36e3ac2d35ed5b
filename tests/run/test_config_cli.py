"""Config loading and the CLI's handling of bad input (exit 2, one line, nothing overwritten)."""

import subprocess
import sys

import pytest

from mfi_drake.errors import ConfigError
from mfi_drake.run.config import dump_run_config, load_run_config


def run_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "mfi_drake.run.cli", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=300)


def test_defaults_are_the_papers():
    config = load_run_config("case1")
    assert config.estimator.mu1 == pytest.approx(0.9996)
    assert config.compensator.F2 == [10.0] * 6
    assert config.scenario.name == "case1"


def test_override_changes_one_field_and_keeps_the_rest():
    base = load_run_config("case2")
    config = load_run_config("case2", overrides=["scenario.duration=1.5",
                                                 "estimator.mu1=0.999"])
    assert config.scenario.duration == 1.5
    assert config.estimator.mu1 == pytest.approx(0.999)
    assert config.estimator.mu2 == base.estimator.mu2
    assert config.scenario.station.surface.hydroelastic_modulus == \
        base.scenario.station.surface.hydroelastic_modulus


def test_dumped_config_loads_back_identically(tmp_path):
    config = load_run_config("incline", overrides=["seed=5"])
    path = tmp_path / "c.yaml"
    path.write_text(dump_run_config(config))
    again = load_run_config("incline", config_file=path)
    assert dump_run_config(again) == dump_run_config(config)


def test_a_config_file_and_set_are_one_loader(tmp_path):
    """The same value through --config and through --set gives the same config, and the same
    refusal (dotted field, value as given)."""
    path = tmp_path / "c.yaml"
    path.write_text("estimator: {mu1: 0.999}\nscenario: {force: {z: [{time: 0.5, value: 8}]}}\n")
    by_file = load_run_config("case1", config_file=path)
    by_set = load_run_config("case1", overrides=["estimator.mu1=0.999",
                                                 "scenario.force.z=[{time: 0.5, value: 8}]"])
    assert dump_run_config(by_file) == dump_run_config(by_set)
    assert by_set.scenario.force.z[0].value == 8.0
    path.write_text("estimator: {Gamma0: [1, x]}\n")
    with pytest.raises(ConfigError) as from_file:
        load_run_config("case1", config_file=path)
    with pytest.raises(ConfigError) as from_set:
        load_run_config("case1", overrides=["estimator.Gamma0=[1, x]"])
    assert str(from_file.value) == str(from_set.value) == \
        "estimator.Gamma0[1]: must be a number (got 'x')"


@pytest.mark.parametrize("kwargs, field", [
    (dict(overrides=["estimator.mu1=1.5"]), "estimator.mu1"),
    (dict(overrides=["estimator.nonsense=1"]), "estimator.nonsense"),
    (dict(overrides=["scenario.duration=-1"]), "scenario.duration"),
    (dict(overrides=["compensator.F2=[10, 10, 0, 10, 10, 10]"]), "compensator.F2"),
    (dict(overrides=["scenario.station.surface.hydroelastic_modulus=0"]),
     "scenario.station.surface.hydroelastic_modulus"),
    (dict(overrides=["scenario.q0=[0, 0, 0, 0, 0, 0, 0]"]), "scenario.q0"),
    (dict(controller="c9"), "controller"),
    (dict(overrides=["bad"]), "--set"),
])
def test_invalid_config_names_the_field(kwargs, field):
    with pytest.raises(ConfigError) as info:
        load_run_config("case1", **kwargs)
    assert info.value.field.startswith(field.split("[")[0])


def test_malformed_yaml_is_rejected(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("estimator: [1,\n")
    with pytest.raises(ConfigError, match="malformed YAML"):
        load_run_config("case1", config_file=path)


def test_unknown_scenario():
    with pytest.raises(ConfigError, match="unknown scenario"):
        load_run_config("case3")


@pytest.mark.parametrize("args, needle", [
    (["simulate", "--scenario", "case7", "--controller", "pd", "--out", "OUT"], "--scenario"),
    (["simulate", "--scenario", "case1", "--controller", "zz", "--out", "OUT"], "controller"),
    (["simulate", "--scenario", "case1", "--controller", "pd", "--out", "OUT",
      "--duration", "-2"], "--duration"),
    (["simulate", "--scenario", "case1", "--controller", "pd", "--out", "OUT",
      "--set", "estimator.mu2=3"], "estimator.mu2"),
    (["simulate", "--scenario", "case1", "--controller", "pd", "--out", "OUT",
      "--set", "estimator.oops=3"], "estimator.oops"),
    (["config", "--scenario", "case1", "--config", "missing.yaml"], "--config"),
])
def test_cli_bad_input_exits_2_with_one_line_and_no_traceback(tmp_path, args, needle):
    args = [str(tmp_path / "out") if a == "OUT" else a for a in args]
    result = run_cli(*args, cwd=tmp_path)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and needle in lines[0], result.stderr
    assert not (tmp_path / "out").exists()


def test_cli_does_not_overwrite_an_existing_run(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "run.json").write_text("precious")
    result = run_cli("simulate", "--scenario", "case1", "--controller", "pd", "--out", str(out),
                     "--duration", "0.01")
    assert result.returncode == 2
    assert "not empty" in result.stderr
    assert (out / "run.json").read_text() == "precious"


def test_cli_malformed_yaml_exits_2(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("scenario: {duration: [\n")
    result = run_cli("simulate", "--scenario", "case1", "--controller", "pd", "--out",
                     str(tmp_path / "out"), "--config", str(bad))
    assert result.returncode == 2
    assert "malformed YAML" in result.stderr and "Traceback" not in result.stderr


def test_cli_config_prints_yaml():
    result = run_cli("config", "--scenario", "case2")
    assert result.returncode == 0
    assert "hydroelastic_modulus: 3000000.0" in result.stdout
