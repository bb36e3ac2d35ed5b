"""``mfi-drake reproduce``: end to end on a tiny duration scale, bad input, and the findings'
logic on synthetic summaries (Sec. IV)."""

import json

import numpy as np
import pytest

from mfi_drake.errors import ConfigError
from mfi_drake.run.cli import main
from mfi_drake.tools.reproduce.findings import aggregate_findings, losses_after
from mfi_drake.tools.reproduce.report import (
    CASE_CONTROLLERS,
    CASES,
    evaluate_findings,
    parse_seeds,
    planned_runs,
    reproduce,
)

FIGURES = ["fig3_target_model", "fig4_case1_c1_c2", "fig5_case1_c3_c4", "fig6_case2_c1_c2",
           "fig7_case2_c3_c4", "fig8_incline_yz", "fig9_estimates"]


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study") / "reproduce"
    code = main(["reproduce", "--out", str(out), "--duration-scale", "0.05", "--jobs", "2",
                 "--seeds", "0", "--with-classic"])
    return code, out


@pytest.mark.slow
def test_reproduce_writes_every_file(tiny_study):
    code, out = tiny_study
    assert code == 0
    tasks = planned_runs(0.05, classic=True, seeds=[0])
    assert len(tasks) == 12 + 10   # the study, and the first seed's variants
    for task in tasks:
        for name in ("run.npz", "run.json"):
            assert (out / "runs" / "seed0" / task["base"] / name).is_file(), (task["name"], name)
    for figure in FIGURES:
        for suffix in (".png", ".svg"):
            path = out / "figures" / f"{figure}{suffix}"
            assert path.is_file() and path.stat().st_size > 1000, path
    assert (out / "metrics.json").is_file() and (out / "REPORT.md").is_file()


@pytest.mark.slow
def test_reproduce_metrics_and_report_cover_every_case_and_finding(tiny_study):
    _, out = tiny_study
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["settings"]["completed"] == metrics["settings"]["runs"] == 22
    assert metrics["settings"]["seeds"] == [0]
    for case in CASES:
        for controller in CASE_CONTROLLERS:
            row = metrics["tables"][f"{case}_{controller}"]
            for key in ("free_space_rms_error", "peak_contact_force", "force_overshoot",
                        "contact_losses", "steady_state_force_error", "settling_time"):
                assert key in row
            run = json.loads((out / "runs" / "seed0" / f"{case}_{controller}"
                              / "run.json").read_text())
            assert run["simulated_time"] == pytest.approx(0.3)
    report = (out / "REPORT.md").read_text()
    ids = [f["id"] for f in metrics["findings"]]
    assert ids == [f"F{i}" for i in range(1, 12)]
    for finding in metrics["findings"]:
        assert finding["status"] in ("holds", "does not hold", "not evaluated")
        assert f"**{finding['id']} {finding['status'].upper()}**: {finding['claim']}" in report
        assert finding["criterion"] in report
    for heading in ("## Case I", "## Case II", "## Findings", "## Continuous y/z tracking",
                    "## Figures", "## C3/C4 with the printed reading"):
        assert heading in report
    assert "fig5_case1_c3_c4.png" in report
    assert "| metric | c1 | c2 | c3 | c4 | impedance_classic |" in report
    assert "case2_impedance_classic" in metrics["tables"]
    # The printed reading's runs: F_d from t = 0, so C3 leaves x_d long before the surface.
    printed = metrics["tables"]["case1_c3_printed"]["free_space_rms_error"]["mean"]
    gated = metrics["tables"]["case1_c3"]["free_space_rms_error"]["mean"]
    assert printed > 5.0 * gated


@pytest.mark.slow
def test_reproduce_past_contact_on_two_seeds(tmp_path):
    """End to end on real contact: case2's c1 and c3 for 1.2 s (first contact about 0.83 s)
    on seeds 0 and 1; the findings machinery judges what the runs allow."""
    out = tmp_path / "contact"
    metrics = reproduce(out, duration_scale=0.2, jobs=2, seeds=[0, 1], variants=False,
                        only=["case2_c1", "case2_c3"])
    assert metrics["settings"]["completed"] == metrics["settings"]["runs"] == 4
    for seed in (0, 1):
        for name in ("case2_c1", "case2_c3"):
            run = metrics["runs"][f"seed{seed}/{name}"]
            assert run["simulated_time"] == pytest.approx(1.2)
            # Both approach at the commanded 0.1 m/s and touch at about 0.83 s.
            assert run["metrics"]["first_contact_time"] == pytest.approx(0.83, abs=0.01)
            assert run["metrics"]["impact_speed"] == pytest.approx(0.1, abs=0.01)
            assert run["metrics"]["peak_contact_force"] > 10.0
    stats = metrics["tables"]["case2_c1"]["peak_contact_force"]
    values = [metrics["runs"][f"seed{s}/case2_c1"]["metrics"]["peak_contact_force"]
              for s in (0, 1)]
    assert stats["values"] == pytest.approx(values)
    assert stats["min"] == pytest.approx(min(values)) and stats["max"] == pytest.approx(
        max(values))
    findings = {f["id"]: f for f in metrics["findings"]}
    # F3 needs only case2_c3: judged on both seeds, its margin the worse seed's losses - 1.
    f3 = findings["F3"]
    losses = {s: metrics["runs"][f"seed{s}/case2_c3"]["metrics"]["contact_losses"]
              for s in (0, 1)}
    assert f3["margins"] == {str(s): losses[s] - 1 for s in (0, 1)} or f3["margins"] == {
        s: losses[s] - 1 for s in (0, 1)}
    assert f3["margin"] == min(losses.values()) - 1
    assert f3["status"] == ("holds" if min(losses.values()) >= 1 else "does not hold")
    for fid in ("F1", "F2", "F9", "F10"):   # their runs are not in the subset
        assert findings[fid]["status"] == "not evaluated"
    report = (out / "REPORT.md").read_text()
    assert "seeds 0, 1" in report and "| F3 |" in report
    # The impact note reads case2's drop test from the run (case1 is not in the subset).
    drop = json.loads((out / "runs" / "seed0" / "case2_c1" / "run.json").read_text())[
        "environment"]["truth"]["drop"]
    assert f"case2 {drop['peak_force']:.1f} N (restitution {drop['restitution']:.2f}" in report
    assert "case1 " not in report.split("The passive bound is the drop test")[1].split("\n")[0]
    assert "## The estimator against the truth and the data" in report


def test_report_printed_cancellation_rows_sit_beside_the_defaults_of_the_same_seed():
    from mfi_drake.tools.reproduce.report import _printed_cancellation_lines

    def run(peak, error):
        return {"metrics": {"peak_contact_force": peak, "contact_losses": 0,
                            "steady_state_force_error": 0.25, "free_space_rms_error": 2e-5,
                            "estimator_error": {"after_contact": {"Ke_error": error}}}}

    assert _printed_cancellation_lines({0: {"case2_c1": run(36.1, 0.09)}}, 0) == []
    by_seed = {0: {"case2_c1": run(36.1, -0.09),
                   "case2_c1_printed_cancellation": run(63.6, 0.44)},
               1: {"case2_c1": run(99.0, 0.0)}}
    rows = [line for line in _printed_cancellation_lines(by_seed, 0)
            if line.startswith("| case2 c1")]
    assert rows == ["| case2 c1, default | 36.1 | 0 | 0.25 | 0.02 | -9 % |",
                    "| case2 c1, as printed | 63.6 | 0 | 0.25 | 0.02 | +44 % |"]


def test_report_estimator_rows_against_truth_and_data():
    from mfi_drake.tools.reproduce.report import _estimator_lines

    after = {"delay": 5.0, "Ke_hat": 2200.0, "Ke_error": 0.1, "Ke_data": 2000.0,
             "Ke_error_data": 0.1}
    plateaus = [{"force": 0.0, "end": 7.0, "Ke_hat": 0.0},
                {"force": 5.6, "end": 15.0, "Ke_hat": 4000.0, "Ke_error": -0.5,
                 "Ke_data": float("nan"), "Ke_error_data": None}]
    by_seed = {3: {"case1_c1": {"metrics": {"estimator_error": {"after_contact": after}}},
                   "incline_c1": {"metrics": {"estimator_error": {
                       "after_contact": after, "force_plateaus": plateaus}}}}}
    lines = _estimator_lines(by_seed, [3])
    rows = [line for line in lines if line.startswith("| 3 |")]
    assert rows == ["| 3 | case1_c1 | 5 s after contact | 2200 | +10 % | 2000 | +10 % |",
                    "| 3 | incline_c1 | plateau 5.6 N, to 15.0 s | 4000 | -50 % | n/a | n/a |"]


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
    (["--seeds", "3:1"], "--seeds"),
    (["--seeds", "a:b"], "--seeds"),
    (["--seeds", "0,0"], "--seeds"),
    (["--seed", "1", "--seeds", "0:2"], "--seed"),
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


# -- the findings' logic on synthetic numbers with known answers -------------------------------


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


def row(c1, c2, c3, c4):
    return dict(zip(CASE_CONTROLLERS, (c1, c2, c3, c4), strict=True))


def _paper_like():
    """Numbers shaped like the paper's findings."""
    peaks = {"case1": row(12.0, 14.0, 8.0, 20.0), "case2": row(13.0, 20.0, 9.0, 30.0)}
    errors = {"case1": row(1e-4, 1e-4, 5e-3, 2e-4), "case2": row(1e-4, 1e-4, 5e-3, 2e-4)}
    losses = {"case1": row(0, 0, 0, 1), "case2": row(0, 0, 1, 2)}
    second = {"case1": row(None, None, None, 8.0), "case2": row(None, None, 5.0, 12.0)}
    out_time = {"case1": row(0.0, 0.0, 0.0, 0.01), "case2": row(0.0, 0.0, 0.02, 0.05)}
    return {case: {c: {"peak_contact_force": peaks[case][c],
                       "free_space_rms_error": errors[case][c],
                       "contact_losses": losses[case][c],
                       "second_contact_peak_force": second[case][c],
                       "time_out_of_contact": out_time[case][c]} for c in CASE_CONTROLLERS}
            for case in CASES}


def _by_id(values, incline=None):
    return {f["id"]: f for f in evaluate_findings(_summaries(values), incline)}


def test_findings_hold_on_numbers_shaped_like_the_paper():
    findings = evaluate_findings(_summaries(_paper_like()))
    assert [f["status"] for f in findings] == ["holds"] * 9 + ["not evaluated"] * 2
    assert all(f["margin"] >= 0 for f in findings[:9])


def test_margins_have_the_stated_values():
    f = _by_id(_paper_like())
    assert f["F1"]["margin"] == pytest.approx(min(12.0 / 8.0, 13.0 / 9.0) / 1.1 - 1)
    assert f["F2"]["margin"] == pytest.approx(5e-3 / 2e-4 / 1.5 - 1)
    assert f["F3"]["margin"] == 0                                     # exactly one loss
    assert f["F4"]["margin"] == pytest.approx(5e-3 / 2e-4 / 2.0 - 1)
    assert f["F5"]["margin"] == pytest.approx(20.0 / 14.0 / 1.1 - 1)
    assert f["F6"]["margin"] == pytest.approx(min(12.0 / 5.0 / 1.1, 0.05 / 0.02 / 1.1,
                                                  12.0 / 8.0) - 1)
    assert f["F7"]["margin"] == 0
    assert f["F9"]["margin"] == pytest.approx(min(14.0 / 12.0 / 1.1 - 1, 7.0 / 2.0 - 1))


def test_f2_a_tie_is_not_a_pass_and_the_gap_must_be_1_5x():
    values = _paper_like()
    values["case1"]["c4"]["free_space_rms_error"] = 0.999 * 5e-3   # 31.0 vs 30.9 mm: a tie
    assert _by_id(values)["F2"]["status"] == "does not hold"
    values["case1"]["c4"]["free_space_rms_error"] = 5e-3 / 1.4    # a gap, but below 1.5x
    assert _by_id(values)["F2"]["status"] == "does not hold"
    values["case1"]["c4"]["free_space_rms_error"] = 5e-3 / 1.6
    f2 = _by_id(values)["F2"]
    assert f2["status"] == "holds" and f2["margin"] == pytest.approx(1.6 / 1.5 - 1)


def test_f1_f5_f8_ties_do_not_pass():
    values = _paper_like()
    values["case2"]["c1"]["peak_contact_force"] = 9.0        # C1 ties C3's 9 N
    assert _by_id(values)["F1"]["status"] == "does not hold"
    values = _paper_like()
    values["case2"]["c2"]["peak_contact_force"] = 29.5       # C4's 30 N barely above
    assert _by_id(values)["F5"]["status"] == "does not hold"
    values = _paper_like()
    values["case1"]["c2"]["free_space_rms_error"] = 4.9e-3   # C2 as bad as C3
    assert _by_id(values)["F8"]["status"] == "does not hold"


def test_f6_uses_the_second_contact_peak_and_time_out_of_contact():
    values = _paper_like()
    # As many losses as C3, but a milder second contact: not worse (the old tie-break passed).
    values["case2"]["c4"].update(contact_losses=1, second_contact_peak_force=5.2,
                                 time_out_of_contact=0.05)
    f6 = _by_id(values)["F6"]
    assert f6["status"] == "does not hold"
    assert f6["margin"] == pytest.approx(min(5.2 / 5.0 / 1.1, 0.05 / 0.02 / 1.1, 5.2 / 8.0) - 1)
    # Longer out of contact but a tie on time: not worse either.
    values["case2"]["c4"].update(second_contact_peak_force=12.0, time_out_of_contact=0.02)
    assert _by_id(values)["F6"]["status"] == "does not hold"
    # C3 never loses contact: any real C4 bounce is worse (ratio over 0 is infinite) ...
    values = _paper_like()
    values["case2"]["c3"].update(contact_losses=0, second_contact_peak_force=None,
                                 time_out_of_contact=0.0)
    assert _by_id(values)["F6"]["status"] == "holds"
    # ... but worst on Case II needs C4's Case II second contact to top its Case I one.
    values["case1"]["c4"]["second_contact_peak_force"] = 15.0
    assert _by_id(values)["F6"]["status"] == "does not hold"
    # No C4 loss on Case II: no second contact at all.
    values = _paper_like()
    values["case2"]["c4"].update(contact_losses=0, second_contact_peak_force=None)
    assert _by_id(values)["F6"]["margin"] == -1.0


def test_f3_f7_count_losses():
    values = _paper_like()
    values["case2"]["c3"]["contact_losses"] = 0
    assert _by_id(values)["F3"]["margin"] == -1
    values = _paper_like()
    values["case1"]["c2"]["contact_losses"] = 2
    f7 = _by_id(values)["F7"]
    assert f7["status"] == "does not hold" and f7["margin"] == -2


def test_f9_needs_a_gap_on_both_cases_growing_on_case2():
    values = _paper_like()
    values["case2"]["c2"]["peak_contact_force"] = 12.0  # C2 below C1 on Case II
    f9 = _by_id(values)["F9"]
    assert f9["status"] == "does not hold" and "-1.0 N" in f9["evidence"]
    values = _paper_like()
    values["case2"]["c2"]["peak_contact_force"] = 14.5  # +1.5 N on II < +2 N on I
    assert _by_id(values)["F9"]["status"] == "does not hold"


def test_f9_is_also_judged_with_the_printed_anchoring():
    summaries = _summaries(_paper_like())
    for case, peak in (("case1", 13.9), ("case2", 19.0)):
        summaries[f"{case}_c1_anchor_measured"] = {
            "status": "completed", "metrics": {"peak_contact_force": peak}}
    f9 = {f["id"]: f for f in evaluate_findings(summaries)}["F9"]
    assert f9["status"] == "holds"                            # ours
    assert f9["printed_anchoring"]["status"] == "does not hold"  # 13.9 vs 14 N: no gap
    assert "printed anchoring" in f9["evidence"]


def test_a_failed_run_leaves_its_findings_not_evaluated():
    summaries = _summaries(_paper_like())
    summaries["case2_c3"]["status"] = "failed"
    findings = {f["id"]: f for f in evaluate_findings(summaries)}
    for fid in ("F1", "F2", "F3"):
        assert findings[fid]["status"] == "not evaluated"
        assert findings[fid]["margin"] is None
    assert findings["F7"]["status"] == "holds"


# -- the incline (F10, F11) --------------------------------------------------------------------


def test_losses_after_the_force_step_are_counted():
    t = np.arange(0.0, 10.0, 0.001)
    force = np.where(t > 1.0, 5.0, 0.0)
    assert losses_after(t, force, 7.0)["losses"] == 0
    bounced = force.copy()
    bounced[(t > 8.0) & (t < 8.1)] = 0.0            # one loss after the step, 0.1 s out
    result = losses_after(t, bounced, 7.0)
    assert result["losses"] == 1
    assert result["time_out_of_contact"] == pytest.approx(0.1, abs=0.002)
    early = force.copy()
    early[(t > 3.0) & (t < 3.1)] = 0.0              # a loss before the step is not counted
    assert losses_after(t, early, 7.0)["losses"] == 0
    lifted = np.where(t > 6.9, 0.0, force)          # out of contact at the step: one loss
    assert losses_after(t, lifted, 7.0)["losses"] == 1
    assert losses_after(t, lifted, 7.0)["time_to_contact"] is None
    lost_at_step = np.where((t >= 7.0) & (t < 7.05), 0.0, force)  # lost at the step itself
    assert losses_after(t, lost_at_step, 7.0)["losses"] == 1
    # Hovering at zero force before the step (F_d = 0), in contact 2 ms after it: no loss.
    hover = np.where(t >= 7.002, 5.0, 0.02)
    result = losses_after(t, hover, 7.0)
    assert result["losses"] == 0
    assert result["time_to_contact"] == pytest.approx(0.002, abs=1e-9)
    hover[(t > 9.0) & (t < 9.2)] = 0.0              # then a real loss
    assert losses_after(t, hover, 7.0)["losses"] == 1


def _incline(step_losses: int, error: float, spread: float = 20.0, truth=None) -> dict:
    window = {axis: {"F_ext_mean": 5.0 + error, "F_d": 5.0, "mean_abs_error": abs(error)}
              for axis in ("y", "z")}
    estimate = {"final": 1000.0, "tail_mean": 1000.0, "tail_spread": spread,
                "converged": spread <= 100.0, "truth_mean": truth,
                "truth_error": None if truth is None else abs(1000.0 - truth) / truth}
    return {"status": "evaluated",
            "metrics": {"first_contact_time": 1.0, "contact_losses": step_losses + 1,
                        "time_out_of_contact": 0.5, "peak_contact_force": 20.0},
            "force_windows": {"before 7 s": window, "before 15 s": window, "end": window},
            "after_step": {"time": 7.0, "losses": step_losses,
                           "time_out_of_contact": 0.1 * step_losses},
            "estimates": {k: dict(estimate) for k in ("Ke_hat_y", "Ke_hat_z", "De_hat_y",
                                                      "De_hat_z")},
            "truth_available": truth is not None}


def test_f10_plateau_within_0_25_n_and_no_loss_after_the_step():
    values = _paper_like()
    good = _by_id(values, _incline(0, 0.2))["F10"]
    assert good["status"] == "holds" and good["margin"] == pytest.approx(0.05)
    assert _by_id(values, _incline(0, -0.3))["F10"]["status"] == "does not hold"  # was 1 N
    lost = _by_id(values, _incline(1, 0.0))["F10"]   # a loss after the force step
    assert lost["status"] == "does not hold" and lost["margin"] == -1.0


def test_f11_spread_and_ground_truth():
    values = _paper_like()
    f11 = _by_id(values, _incline(0, 0.0, spread=50.0))["F11"]
    assert f11["status"] == "holds" and "No ground truth" in f11["evidence"]
    assert f11["margin"] == pytest.approx(0.5)
    assert _by_id(values, _incline(0, 0.0, spread=150.0))["F11"]["status"] == "does not hold"
    # With the truth: 1000 against 1300 N/m is 23 % off (> 20 % on K_e).
    far = _by_id(values, _incline(0, 0.0, spread=50.0, truth=1300.0))["F11"]
    assert far["status"] == "does not hold" and "truth 1300.0" in far["evidence"]
    near = _by_id(values, _incline(0, 0.0, spread=50.0, truth=1200.0))["F11"]
    assert near["status"] == "holds"
    assert near["margin"] == pytest.approx(1 - (200.0 / 1200.0) / 0.2)   # below spread's 0.5


def test_estimate_summary_compares_with_the_logged_truth():
    from mfi_drake.tools.reproduce.findings import estimate_summary

    t = np.linspace(0.0, 10.0, 1001)
    series = np.full((t.size, 3), 900.0)
    truth = np.full((t.size, 3), 1000.0)
    truth[:500] = np.nan
    out = estimate_summary(t, series, truth)
    assert out["z"]["truth_mean"] == pytest.approx(1000.0)
    assert out["z"]["truth_error"] == pytest.approx(0.1)
    assert estimate_summary(t, series)["z"]["truth_error"] is None


# -- over seeds -------------------------------------------------------------------------------


def test_a_finding_holds_only_when_it_holds_on_every_seed():
    good = evaluate_findings(_summaries(_paper_like()))
    values = _paper_like()
    values["case2"]["c3"]["contact_losses"] = 0
    bad = evaluate_findings(_summaries(values))
    merged = {f["id"]: f for f in aggregate_findings({0: good, 1: bad, 2: good})}
    assert merged["F3"]["status"] == "does not hold"
    assert merged["F3"]["worst_seed"] == 1 and merged["F3"]["margin"] == -1
    assert merged["F3"]["margins"] == {0: 0, 1: -1, 2: 0}
    assert merged["F2"]["status"] == "holds"
    assert merged["F10"]["status"] == "not evaluated"


def test_parse_seeds():
    assert parse_seeds("0:5") == [0, 1, 2, 3, 4]
    assert parse_seeds("7") == [7]
    assert parse_seeds("0,2,9") == [0, 2, 9]
    for bad in ("5:5", "-1:2", "x", "1,1"):
        with pytest.raises(ConfigError, match="--seeds"):
            parse_seeds(bad)


def test_planned_runs_cover_every_seed_and_the_variants_once():
    tasks = planned_runs(1.0, seeds=[0, 1, 2, 3, 4])
    assert len(tasks) == 5 * 10 + 10
    assert {t["seed"] for t in tasks} == {0, 1, 2, 3, 4}
    variants = [t for t in tasks
                if t["base"].endswith(("_printed", "_anchor_measured", "_printed_cancellation"))]
    assert len(variants) == 10 and {t["seed"] for t in variants} == {0}
    printed = {t["base"]: t["overrides"] for t in variants
               if t["base"].endswith("_printed_cancellation")}
    assert sorted(printed) == ["case1_c1_printed_cancellation", "case1_c2_printed_cancellation",
                               "case2_c1_printed_cancellation", "case2_c2_printed_cancellation"]
    assert all("model_reaching.force_admission=full" in o for o in printed.values())
    assert all(t["name"] == f"seed{t['seed']}/{t['base']}" for t in tasks)
