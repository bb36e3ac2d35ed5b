"""``mfi-drake reproduce``: end to end on a tiny duration scale, bad input, and the findings'
logic on synthetic summaries (DIGEST section 9)."""

import json

import pytest

from mfi_drake.run.cli import main
from mfi_drake.tools.reproduce.report import (
    CASE_CONTROLLERS,
    CASES,
    evaluate_findings,
    planned_runs,
)

FIGURES = ["fig3_target_model", "fig4_case1_c1_c2", "fig5_case1_c3_c4", "fig6_case2_c1_c2",
           "fig7_case2_c3_c4", "fig8_incline_yz", "fig9_estimates"]


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study") / "reproduce"
    code = main(["reproduce", "--out", str(out), "--duration-scale", "0.05", "--jobs", "2",
                 "--with-classic"])
    return code, out


@pytest.mark.slow
def test_reproduce_writes_every_file(tiny_study):
    code, out = tiny_study
    assert code == 0
    for task in planned_runs(0.05, classic=True):
        for name in ("run.npz", "run.json"):
            assert (out / "runs" / task["name"] / name).is_file(), (task["name"], name)
    for figure in FIGURES:
        for suffix in (".png", ".svg"):
            path = out / "figures" / f"{figure}{suffix}"
            assert path.is_file() and path.stat().st_size > 1000, path
    assert (out / "metrics.json").is_file() and (out / "REPORT.md").is_file()


@pytest.mark.slow
def test_reproduce_metrics_and_report_cover_every_case_and_finding(tiny_study):
    _, out = tiny_study
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["settings"]["completed"] == metrics["settings"]["runs"] == 12
    for case in CASES:
        for controller in CASE_CONTROLLERS:
            row = metrics["tables"][case][controller]
            for key in ("free_space_rms_error", "peak_contact_force", "force_overshoot",
                        "contact_losses", "steady_state_force_error", "settling_time"):
                assert key in row
            run = json.loads((out / "runs" / f"{case}_{controller}" / "run.json").read_text())
            assert run["simulated_time"] == pytest.approx(0.3)
    report = (out / "REPORT.md").read_text()
    ids = [f["id"] for f in metrics["findings"]]
    assert ids == [f"F{i}" for i in range(1, 12)]
    for finding in metrics["findings"]:
        assert finding["status"] in ("holds", "does not hold", "not evaluated")
        assert f"**{finding['id']} {finding['status'].upper()}**: {finding['claim']}" in report
        assert finding["criterion"] in report
    for heading in ("## Case I", "## Case II", "## Findings", "## Continuous y/z tracking",
                    "## Figures"):
        assert heading in report
    assert "fig5_case1_c3_c4.png" in report
    assert "| metric | c1 | c2 | c3 | c4 | impedance_classic |" in report
    assert "impedance_classic" in metrics["tables"]["case2"]
    assert "Control run (not in the paper): c2" in report


def test_reproduce_refuses_an_existing_non_empty_dir(tmp_path, capsys):
    out = tmp_path / "taken"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["reproduce", "--out", str(out), "--duration-scale", "0.05"]) == 2
    assert "--out" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["keep.txt"]


@pytest.mark.parametrize("args, field", [
    (["--duration-scale", "0"], "--duration-scale"),
    (["--duration-scale", "-1"], "--duration-scale"),
    (["--duration-scale", "nan"], "--duration-scale"),
    (["--duration-scale", "100"], "--duration-scale"),
    (["--jobs", "0"], "--jobs"),
    (["--seed", "-3"], "--seed"),
])
def test_reproduce_rejects_bad_input_before_running(tmp_path, capsys, args, field):
    out = tmp_path / "new"
    assert main(["reproduce", "--out", str(out), *args]) == 2
    assert field in capsys.readouterr().err
    assert not out.exists()


def test_reproduce_rejects_a_non_number(tmp_path):
    with pytest.raises(SystemExit) as error:
        main(["reproduce", "--out", str(tmp_path / "x"), "--duration-scale", "fast"])
    assert error.value.code == 2


# -- the findings' logic ------------------------------------------------------------------------


def _summaries(values: dict) -> dict:
    """Completed summaries with the given metrics per (case, controller)."""
    out = {}
    for case in CASES:
        for controller in CASE_CONTROLLERS:
            metrics = {"first_contact_time": 0.8, "impact_speed": 0.1,
                       "time_out_of_contact": 0.0, "second_contact_peak_force": None,
                       "free_space_rms_reference_error": 1e-4}
            metrics.update(values[case][controller])
            out[f"{case}_{controller}"] = {"name": f"{case}_{controller}", "status": "completed",
                                           "metrics": metrics}
    return out


def _paper_like():
    """Numbers shaped like the paper's findings."""
    def row(c1, c2, c3, c4):
        return dict(zip(CASE_CONTROLLERS, (c1, c2, c3, c4), strict=True))

    peaks = {"case1": row(12.0, 14.0, 8.0, 20.0), "case2": row(13.0, 20.0, 9.0, 30.0)}
    errors = {"case1": row(1e-4, 1e-4, 5e-3, 2e-4), "case2": row(1e-4, 1e-4, 5e-3, 2e-4)}
    losses = {"case1": row(0, 0, 0, 1), "case2": row(0, 0, 1, 2)}
    return {case: {c: {"peak_contact_force": peaks[case][c],
                       "free_space_rms_error": errors[case][c],
                       "contact_losses": losses[case][c]} for c in CASE_CONTROLLERS}
            for case in CASES}


def test_findings_hold_on_numbers_shaped_like_the_paper():
    findings = evaluate_findings(_summaries(_paper_like()))
    assert [f["status"] for f in findings] == ["holds"] * 9 + ["not evaluated"] * 2


def test_a_finding_that_fails_says_so_with_the_numbers():
    values = _paper_like()
    values["case2"]["c3"]["peak_contact_force"] = 50.0  # C3 no longer the most compliant
    values["case2"]["c2"]["peak_contact_force"] = 12.0  # C2 below C1 on Case II
    findings = {f["id"]: f for f in evaluate_findings(_summaries(values))}
    assert findings["F1"]["status"] == "does not hold"
    assert "c3 50.0" in findings["F1"]["evidence"]
    assert findings["F9"]["status"] == "does not hold"
    assert "-1.0 N" in findings["F9"]["evidence"]
    assert findings["F7"]["status"] == "holds"


def test_a_failed_run_leaves_its_findings_not_evaluated():
    summaries = _summaries(_paper_like())
    summaries["case2_c3"]["status"] = "failed"
    findings = {f["id"]: f for f in evaluate_findings(summaries)}
    for fid in ("F1", "F2", "F3"):
        assert findings[fid]["status"] == "not evaluated"
    assert findings["F7"]["status"] == "holds"


def _incline(losses: int, error: float) -> dict:
    window = {axis: {"F_ext_mean": 5.0 + error, "F_d": 5.0, "mean_abs_error": error}
              for axis in ("y", "z")}
    estimate = {"final": 1000.0, "tail_mean": 1000.0, "tail_spread": 20.0, "converged": True}
    return {"status": "evaluated",
            "metrics": {"first_contact_time": 1.0, "contact_losses": losses,
                        "time_out_of_contact": 0.5 * losses, "peak_contact_force": 20.0},
            "force_windows": {"before 7 s": window, "before 15 s": window, "end": window},
            "estimates": {k: dict(estimate) for k in ("Ke_hat_y", "Ke_hat_z", "De_hat_y",
                                                      "De_hat_z")},
            "motion": {"max_rise_above_surface": 0.1, "max_reference_deviation": 0.12}}


def test_incline_findings():
    summaries = _summaries(_paper_like())
    good = {f["id"]: f for f in evaluate_findings(summaries, _incline(0, 0.3))}
    assert good["F10"]["status"] == "holds" and good["F11"]["status"] == "holds"
    # Losing contact alone (e.g. while F_d = 0) does not fail F10; missing the force does.
    lost = {f["id"]: f for f in evaluate_findings(summaries, _incline(3, 0.3))}
    assert lost["F10"]["status"] == "holds"
    # With a ground truth in the log, F11 judges K^_e against it, not the spread.
    truthful = _incline(0, 0.3)
    truthful["truth"] = {"before 15 s": {"Ke_true": 9000.0, "Ke_hat": 8000.0, "error": -1 / 9},
                         "end": {"Ke_true": 11000.0, "Ke_hat": 7000.0, "error": -4 / 11}}
    judged = {f["id"]: f for f in evaluate_findings(summaries, truthful)}
    assert judged["F11"]["status"] == "does not hold"
    assert "local stiffness 11000 N/m (-36.4%)" in judged["F11"]["evidence"]
    truthful["truth"]["end"].update(Ke_hat=10000.0, error=-1 / 11)
    judged = {f["id"]: f for f in evaluate_findings(summaries, truthful)}
    assert judged["F11"]["status"] == "holds"
    incline = _incline(12, 4.0)
    incline["control_c2"] = _incline(1, 0.2)
    bad = {f["id"]: f for f in evaluate_findings(summaries, incline)}
    assert bad["F10"]["status"] == "does not hold"
    assert "up to 100 mm above it" in bad["F10"]["evidence"]
    assert "is the replanner" in bad["F10"]["evidence"]
