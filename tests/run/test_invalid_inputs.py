"""Every invalid input is rejected before anything runs, naming the dotted field and the rule.

Through ``load_run_config`` overrides and through the CLI: exit status 2, one line on stderr,
no traceback, and an existing output folder is left exactly as it was.
"""

import subprocess
import sys

import pytest

from mfi_drake.errors import ConfigError
from mfi_drake.run.config import load_run_config

S = "scenario.station"

#: (override, dotted field the message must name, words of the rule it must state)
INVALID = [
    ("estimator.mu1=1.5", "estimator.mu1", "must be in"),
    ("estimator.nonsense=1", "estimator.nonsense", "unknown config key"),
    ("estimator.forgetting=none", "estimator.forgetting", "must be one of"),
    (f"{S}.plate.K_e=-1", f"{S}.plate.K_e", "must be > 0"),
    (f"{S}.plate.enabled=true", f"{S}.plate.enabled", "moving surface",
     [f"{S}.surface.motion_times=[1.0, 2.0]", f"{S}.surface.motion_offsets=[0, 0]"]),
    ("scenario.duration=-1", "scenario.duration", "must be > 0"),
    ("seed=-3", "seed", "non-negative integer"),
    ("compensator.F2=[10, 10, 0, 10, 10, 10]", "compensator.F2", "non-singular"),
    ("compensator.F2=[5, 5, 5, 5, 5, 5]", "model_reaching.F2", "must equal compensator.F2"),
    ("model_reaching.F1=[0.2, 0.1, 0.1, 0.1, 0.1, 0.1]", "model_reaching.F1",
     "must equal compensator.F1"),
    ("model_reaching.mass_scale=0", "model_reaching.mass_scale", "must be > 0"),
    ("model_reaching.mass_scale=20", "model_reaching.mass_scale", "must be in [0.1, 10]"),
    ("model_reaching.controller_model=X", "model_reaching.controller_model", "must be one of"),
    ("model_reaching.K_s=[1, 1, 1]", "model_reaching.K_s", "list of 6 numbers"),
    ("model_reaching.tau_max=[100, 87, 87, 87, 12, 12, 12]", "model_reaching.tau_max",
     "must not exceed"),
    (f"{S}.plant.inertials=Z", f"{S}.plant.inertials", "must be one of"),
    (f"{S}.plant.discrete_contact_approximation=euler",
     f"{S}.plant.discrete_contact_approximation", "must be one of"),
    (f"{S}.plant.time_step=0", f"{S}.plant.time_step", "must be > 0"),
    (f"{S}.surface.hydroelastic_modulus=0", f"{S}.surface.hydroelastic_modulus", "must be > 0"),
    (f"{S}.surface.normal=[0, 0, 0]", f"{S}.surface.normal", "non-zero"),
    (f"{S}.surface.motion_times=[1.0, 2.0]", f"{S}.surface.motion_offsets",
     "as many entries"),
    (f"{S}.surface.motion_times=[2.0, 1.0]", f"{S}.surface.motion_times",
     "strictly increasing", [f"{S}.surface.motion_offsets=[0, 0]"]),
    (f"{S}.surface.motion_offsets=[0, -0.5]", f"{S}.surface.motion_offsets", "within",
     [f"{S}.surface.motion_times=[1.0, 5.0]"]),
    (f"{S}.surface.motion_offsets=[0, -0.1]", f"{S}.surface.motion_offsets",
     "speed must be <=", [f"{S}.surface.motion_times=[1.0, 1.01]"]),
    (f"{S}.sensor.noise_force=-0.1", f"{S}.sensor.noise_force", "must be >= 0"),
    (f"{S}.sensor.noise_distribution=pink", f"{S}.sensor.noise_distribution", "must be one of"),
    (f"{S}.sensor.bias_force=[1, 2]", f"{S}.sensor.bias_force", "list of 3 numbers"),
    (f"{S}.sensor.dropout_rate=1.0", f"{S}.sensor.dropout_rate", "must be in [0, 1)"),
    (f"{S}.sensor.dropout_rate=.nan", f"{S}.sensor.dropout_rate", "finite"),
    (f"{S}.sensor.spike_rate=2", f"{S}.sensor.spike_rate", "must be in [0, 1]"),
    (f"{S}.sensor.spike_force=-20", f"{S}.sensor.spike_force", "must be in [0, 10000]"),
    (f"{S}.sensor.tare_duration=0.0001", f"{S}.sensor.tare_duration", "at least one period"),
    (f"{S}.sensor.tare_duration=-1", f"{S}.sensor.tare_duration", "must be in [0, 10]"),
    (f"{S}.sensor.cutoff_frequency=900", f"{S}.sensor.cutoff_frequency", "Nyquist"),
    ("scenario.q0=[0, 0, 0, 0, 0, 0, 0]", "scenario.q0[3]", "joint limits"),
    ("scenario.motion.waypoints=[[0, 0, 0], [0, 0, 0.1]]", "scenario.motion.waypoints[0]",
     "tool point at q0"),
    ("scenario.name=case2", "scenario.name", "must match --scenario"),
    ("controller=c9", "controller", "unknown controller"),
    ("bad", "--set", "expected dotted.key=value"),
]


def _case(item):
    override, field, rule = item[:3]
    extra = item[3] if len(item) > 3 else []
    return pytest.param([*extra, override], field, rule, id=field + ":" + rule)


def test_the_list_is_long_and_distinct():
    assert len(INVALID) >= 20
    assert len({(item[1], item[2]) for item in INVALID}) == len(INVALID)


@pytest.mark.parametrize("overrides, field, rule", [_case(item) for item in INVALID])
def test_load_run_config_names_field_and_rule(overrides, field, rule):
    with pytest.raises(ConfigError) as info:
        load_run_config("case1", overrides=overrides)
    assert info.value.field == field, str(info.value)
    assert rule in info.value.rule, str(info.value)
    assert str(info.value).startswith(f"{field}: ")


def run_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "mfi_drake.run.cli", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=300)


#: A sample of the list (each CLI call is a fresh interpreter, ~2 s) plus CLI-only inputs.
CLI_CASES = [
    (["--set", INVALID[i][0], *sum((["--set", e] for e in
                                    (INVALID[i][3] if len(INVALID[i]) > 3 else [])), [])],
     INVALID[i][1], INVALID[i][2])
    for i in (5, 18, 22)
] + [
    (["--duration", "0"], "--duration", "must be > 0"),
    (["--seed", "-1"], "--seed", "must be >= 0"),
]


@pytest.mark.parametrize("extra, field, rule", CLI_CASES, ids=[c[1] for c in CLI_CASES])
def test_cli_exits_2_with_one_line_and_leaves_results_untouched(tmp_path, extra, field, rule):
    out = tmp_path / "existing"
    out.mkdir()
    (out / "run.json").write_text('{"status": "completed"}\n')
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    fresh = tmp_path / "fresh"
    # A fresh folder: validation must reject before anything is created.
    result = run_cli("simulate", "--scenario", "case1", "--controller", "c1",
                     "--out", str(fresh), *extra)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stderr
    assert f"{field}: " in lines[0] and rule in lines[0], lines[0]
    assert not fresh.exists()
    # An existing results folder is never overwritten, whatever else is wrong.
    result = run_cli("simulate", "--scenario", "case1", "--controller", "c1",
                     "--out", str(out), *extra)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
