"""``mfi-drake certify`` on bad evidence: an unreadable or incomplete run
folder is exit 2 with one line naming the file and the key; non-finite samples in a signal a
check needs make that check fail or be not applicable with the count, never a clean pass; a
run on which no check applies (a pd run) is exit 3, not "holds"."""

import json
from pathlib import Path

import numpy as np
import pytest

from mfi_drake.errors import EXIT_FAIL, EXIT_NOT_APPLICABLE, EXIT_OK, EXIT_USAGE
from mfi_drake.run.cli import main

#: Tolerances under which the clean c1 run passes every check that applies (exit 0), so that
#: bad evidence has a pass to spoil.
LOOSE = ["--tolerance", "theorem2=1", "--tolerance", "s_reach=1"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """One case1 c1 run of 1.3 s (contact at ~0.83 s, so that more than half of the contact
    steps are tested after the rebounding impact; exponential forgetting, under which the
    least-squares check applies) and one pd run of 0.3 s, each certified once (clean, the
    certificate kept outside the run folder)."""
    root = tmp_path_factory.mktemp("certify_evidence")
    c1, pd = root / "c1", root / "pd"
    common = ["simulate", "--scenario", "case1"]
    assert main(common + ["--controller", "c1", "--duration", "1.3", "--out", str(c1),
                          "--set", "estimator.forgetting=exponential"]) == 0
    assert main(common + ["--controller", "pd", "--duration", "0.3", "--out", str(pd)]) == 0
    clean = {}
    for name, extra in (("strict", []), ("loose", LOOSE)):
        out = root / f"clean_{name}.json"
        clean[name] = (main(["certify", str(c1), "--out", str(out)] + extra),
                       json.loads(out.read_text()))
    return {"c1": c1, "pd": pd, "clean": clean, "root": root}


def _copy(source: Path, target: Path) -> Path:
    target.mkdir()
    for name in ("run.npz", "run.json"):
        (target / name).write_bytes((source / name).read_bytes())
    return target


def _edit_log(folder: Path, edit) -> None:
    with np.load(folder / "run.npz") as data:
        log = {k: np.array(data[k]) for k in data.files}
    edit(log)
    np.savez_compressed(folder / "run.npz", **log)


def _edit_json(folder: Path, edit) -> None:
    run = json.loads((folder / "run.json").read_text())
    edit(run)
    (folder / "run.json").write_text(json.dumps(run))


def _one_line_error(capsys) -> str:
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in captured.err, captured.err
    return lines[0]


def _drop_tau(log):
    del log["tau"]


def _cut_in_half(folder):
    data = (folder / "run.npz").read_bytes()
    (folder / "run.npz").write_bytes(data[: len(data) // 2])


def _del_compensator_A(run):
    del run["config"]["compensator"]["A"]


def _del_environment(run):
    del run["environment"]


@pytest.mark.parametrize("case, corrupt, fragment", [
    ("truncated_npz", _cut_in_half, "run.npz: unreadable or truncated"),
    ("no_run_json", lambda f: (f / "run.json").unlink(), "run.json: missing"),
    ("no_npz", lambda f: (f / "run.npz").unlink(), "run.npz: missing"),
    ("half_json", lambda f: (f / "run.json").write_text('{"config": {'),
     "run.json: unreadable or truncated"),
    ("json_key", lambda f: _edit_json(f, _del_compensator_A),
     "run.json:config.compensator.A: key missing"),
    ("json_top_key", lambda f: _edit_json(f, _del_environment),
     "run.json:environment: key missing"),
    ("npz_key", lambda f: _edit_log(f, _drop_tau), "run.npz:tau: array missing from the log"),
])
def test_unreadable_or_incomplete_run_folder_is_one_line_exit_2(runs, tmp_path, capsys, case,
                                                                 corrupt, fragment):
    folder = _copy(runs["c1"], tmp_path / case)
    corrupt(folder)
    capsys.readouterr()
    assert main(["certify", str(folder)]) == EXIT_USAGE
    line = _one_line_error(capsys)
    assert fragment in line and str(folder) in line
    assert not (folder / "certificate.json").exists()


def _nan_rows(name, rows, column=None):
    def edit(log):
        if column is None:
            log[name][rows] = np.nan
        else:
            log[name][rows, column] = np.nan
    return edit


def test_nan_rows_in_tau_are_counted_and_spoil_the_pass(runs, tmp_path, capsys):
    """50 NaN rows of tau: Theorem 2 leaves them out (``non_finite_log``) and, with the loose
    tolerances under which the clean run holds (exit 0), is not applicable (exit 3)."""
    assert runs["clean"]["loose"][0] == EXIT_OK
    folder = _copy(runs["c1"], tmp_path / "tau")
    _edit_log(folder, _nan_rows("tau", slice(300, 350)))
    capsys.readouterr()
    assert main(["certify", str(folder)] + LOOSE) == EXIT_NOT_APPLICABLE
    out = capsys.readouterr().out
    assert "NOT APPLICABLE" in out and "non-finite samples in the log: theorem2" in out
    assert "holds" not in out
    certificate = json.loads((folder / "certificate.json").read_text())
    t2 = certificate["certificates"]["theorem2"]
    assert t2["status"] == "not_applicable" and t2["counts"]["non_finite_log"] == {"tau": 50}
    assert t2["counts"]["not_applicable"]["non_finite_log"] == 50
    assert "tau 50" in t2["reason"]
    assert certificate["not_applicable_by_evidence"] == ["theorem2"]
    assert certificate["non_finite_log"]["tau"] == 50
    # with the default tolerances the clean run holds (exit 0) and the NaN rows make it not
    # applicable; a run that fails on its finite steps (here the run.json's bounds of (27)
    # zeroed: d = epsilon against the RL model's error) stays a failure with the count
    code, clean = runs["clean"]["strict"]
    assert code == EXIT_OK and clean["certificates"]["theorem2"]["status"] == "pass"
    assert main(["certify", str(folder), "--out", str(tmp_path / "nan.json")]) \
        == EXIT_NOT_APPLICABLE

    def zero_bounds(run):
        for name in ("delta_MO", "delta_CO", "delta_GO", "delta_F"):
            run["metrics"]["controller"]["model_error_bounds"][name] = 0.0

    _edit_json(folder, zero_bounds)
    out = tmp_path / "strict.json"
    assert main(["certify", str(folder), "--out", str(out)]) == EXIT_FAIL
    strict = json.loads(out.read_text())["certificates"]["theorem2"]
    assert strict["status"] == "fail" and strict["counts"]["non_finite_log"] == {"tau": 50}


def test_nan_in_q_spoils_every_check_that_reads_it(runs, tmp_path):
    """q gives M_O and x' = J_v q': Theorem 2, the estimator's replay and the energy balance
    read it; each that passed clean is not applicable with the count, and none is a pass."""
    clean = runs["clean"]["loose"][1]["certificates"]
    folder = _copy(runs["c1"], tmp_path / "q")
    _edit_log(folder, _nan_rows("q", slice(400, 450), 3))
    assert main(["certify", str(folder)] + LOOSE) == EXIT_NOT_APPLICABLE
    results = json.loads((folder / "certificate.json").read_text())["certificates"]
    for name in ("theorem2", "least_squares", "energy_balance"):
        assert clean[name]["status"] == "pass"
        assert results[name]["status"] == "not_applicable", name
        assert results[name]["counts"]["non_finite_log"] == {"q": 50}, name
    # passivity and reaching do not read q: unchanged
    assert results["passivity"]["status"] == clean["passivity"]["status"] == "pass"
    assert results["reaching"]["status"] == clean["reaching"]["status"] == "pass"


def test_nan_in_F_ext_is_not_a_storage_reset(runs, tmp_path):
    clean = runs["clean"]["loose"][1]["certificates"]
    folder = _copy(runs["c1"], tmp_path / "F_ext")
    _edit_log(folder, _nan_rows("F_ext", slice(900, 920), 2))   # in contact
    assert main(["certify", str(folder)] + LOOSE) in (EXIT_FAIL, EXIT_NOT_APPLICABLE)
    results = json.loads((folder / "certificate.json").read_text())["certificates"]
    energy = results["energy_balance"]
    assert (energy["counts"]["not_applicable"]["storage_reset"]
            == clean["energy_balance"]["counts"]["not_applicable"]["storage_reset"])
    assert energy["counts"]["not_applicable"]["non_finite"] > 0
    assert energy["counts"]["non_finite_log"] == {"F_ext": 20}
    for name in ("theorem1", "least_squares", "energy_balance"):
        assert results[name]["status"] != "pass", name
    assert results["least_squares"]["counts"]["non_finite_log"] == {"F_ext": 20}


def test_a_pd_run_is_not_applicable_not_holds(runs, capsys):
    folder = runs["pd"]
    capsys.readouterr()
    assert main(["certify", str(folder)]) == EXIT_NOT_APPLICABLE
    out = capsys.readouterr().out
    assert "NOT APPLICABLE (no check applies to this run (controller pd))" in out
    assert "holds" not in out
    certificate = json.loads((folder / "certificate.json").read_text())
    assert certificate["verdict"] == "not_applicable" and certificate["applicable"] == []
    assert certificate["holds"] is None
    assert all(r["status"] == "not_applicable" for r in certificate["certificates"].values())
