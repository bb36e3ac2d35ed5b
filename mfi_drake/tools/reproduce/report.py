"""``mfi-drake reproduce``: the paper's experiments (Sec. IV) in one command.

    mfi-drake reproduce --out DIR [--duration-scale F] [--jobs N] [--seeds 0:5] [--with-classic]

Runs c1-c4 on case1 and case2 (Figs. 4-7), c1 on the inclined surface (Figs. 8-9) and c2 there
as a control run (not in the paper), on every seed, on the sweep engine
(:mod:`mfi_drake.tools.sweep.engine`); the first seed also runs the variants the report sets
beside the defaults (:data:`VARIANTS`). Writes ``DIR/runs/seed<S>/<scenario>_<controller>/``,
``DIR/figures/`` (the first seed's, :mod:`.figures`), ``DIR/metrics.json`` and
``DIR/REPORT.md``: per case a table of metrics (mean and min-max over the seeds) and each of
the paper's findings (:mod:`.findings`) with its worst-seed margin and evidence.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

from mfi_drake.errors import EXIT_FAIL, EXIT_OK, ConfigError, json_safe
from mfi_drake.tools.reproduce.findings import (
    CASE_CONTROLLERS,
    CASES,
    FINISHED,
    aggregate_findings,
    evaluate_findings,
    fmt,
    incline_summary,
    metric_statistics,
)

#: s: the approach takes 0.8-1.0 s, leaving 5 s in contact, the span the paper plots after its
#: contact (its runs are 10 s with a longer approach). ``--duration-scale`` multiplies both.
CASE_DURATION = 6.0
INCLINE_DURATION = 20.0  # s, the incline's force steps come at 7 s and 15 s
CLASSIC = "impedance_classic"
#: Fig. 8's target model change (Sec. IV): from K_d = diag(300, 300, 300, .5, .5, .5),
#: K_f = 0 to K_d = diag(300, 0, 0, .5, .5, .5), K_f = diag(0, -0.5, -0.5, 0, 0, 0). The run
#: config's default target model is Figs. 4-7's (z only), so the incline runs set it.
INCLINE_TARGET_MODEL = (
    "target_model.Kd_contact=[300.0, 0.0, 0.0, 0.5, 0.5, 0.5]",
    "target_model.Kf_contact=[0.0, -0.5, -0.5, 0.0, 0.0, 0.0]",
)
DEFAULT_SEEDS = (0, 1, 2, 3, 4)
#: The law as (30) prints it along the force axes, measured beside the defaults
#: (docs/design/model_reaching.md): the measured force cancelled in full from the first
#: touch, and no contact nulling on the motion axes.
PRINTED_CANCELLATION = ("model_reaching.force_admission=full",
                        "model_reaching.contact_nulling_rate=0")
#: Variant runs of the first seed: (suffix, scenario controller, overrides).
VARIANTS = (
    ("printed", "c3", ("impedance.force_onset=start",)),
    ("printed", "c4", ("impedance.force_onset=start",)),
    ("anchor_measured", "c1", ("replanner.anchor_velocity=measured",)),
    ("printed_cancellation", "c1", PRINTED_CANCELLATION),
    ("printed_cancellation", "c2", PRINTED_CANCELLATION),
)


TABLE_COLUMNS = [
    ("free_space_rms_error", "free-space RMS error |x - x_d| (mm)", 1e3, "{:.2f}"),
    ("free_space_rms_reference_error", "free-space RMS error to own reference (mm)", 1e3,
     "{:.2f}"),
    ("first_contact_time", "first contact (s)", 1.0, "{:.3f}"),
    ("impact_speed", "impact speed (m/s)", 1.0, "{:.3f}"),
    ("peak_contact_force", "peak contact force (N)", 1.0, "{:.1f}"),
    ("second_contact_peak_force", "peak force after the first loss (N)", 1.0, "{:.1f}"),
    ("force_overshoot", "overshoot over F_d (N)", 1.0, "{:.1f}"),
    ("contact_losses", "contact losses (second contacts)", 1.0, "{:.1f}"),
    ("time_out_of_contact", "time out of contact after first (s)", 1.0, "{:.3f}"),
    ("steady_state_force_error", "steady-state force error (N)", 1.0, "{:.2f}"),
    ("settling_time", "force settling time (s)", 1.0, "{:.2f}"),
]


def parse_seeds(text: str) -> list[int]:
    """``"0:5"`` -> [0, 1, 2, 3, 4]; ``"3"`` -> [3]; ``"0,2,7"`` -> [0, 2, 7]."""
    text = str(text).strip()
    try:
        if ":" in text:
            start, _, stop = text.partition(":")
            seeds = list(range(int(start), int(stop)))
        else:
            seeds = [int(part) for part in text.split(",")]
    except ValueError:
        raise ConfigError("--seeds", f"expected A:B, S or S1,S2,... (got {text!r})") from None
    if not seeds:
        raise ConfigError("--seeds", f"selects no seed (got {text!r})")
    if any(s < 0 for s in seeds):
        raise ConfigError("--seeds", f"seeds must be >= 0 (got {text!r})")
    if len(set(seeds)) != len(seeds):
        raise ConfigError("--seeds", f"repeats a seed (got {text!r})")
    return seeds


def planned_runs(duration_scale: float, classic: bool = False, seeds=(0,),
                 variants: bool = True) -> list[dict]:
    """The runs of the study: name (``seed<S>/<base>``), base name, scenario, controller, seed,
    simulated duration (s), overrides. ``classic`` adds Franka's example impedance law on case1
    and case2 (table only); ``variants`` adds :data:`VARIANTS` on the first seed."""
    controllers = CASE_CONTROLLERS + (CLASSIC,) if classic else CASE_CONTROLLERS
    base = [{"base": f"{case}_{c}", "scenario": case, "controller": c,
             "duration": CASE_DURATION * duration_scale}
            for case in CASES for c in controllers]
    base.append({"base": "incline_c1", "scenario": "incline", "controller": "c1",
                 "duration": INCLINE_DURATION * duration_scale,
                 "overrides": list(INCLINE_TARGET_MODEL)})
    # A control run, not in the paper: c2 (the same chain without the replanner) on the same
    # incline, so the report can tell a fault of the replanning chain from one of the scenario.
    base.append({"base": "incline_c2", "scenario": "incline", "controller": "c2",
                 "duration": INCLINE_DURATION * duration_scale,
                 "overrides": list(INCLINE_TARGET_MODEL)})
    extra = [{"base": f"{case}_{c}_{suffix}", "scenario": case, "controller": c,
              "duration": CASE_DURATION * duration_scale, "overrides": list(overrides)}
             for suffix, c, overrides in VARIANTS for case in CASES] if variants else []
    runs = []
    for index, seed in enumerate(seeds):
        for task in base + (extra if index == 0 else []):
            runs.append(dict(task, name=f"seed{seed}/{task['base']}", seed=seed))
    return runs


# ---------------------------------------------------------------------------------------------
# Running


def _summary(task: dict, result: dict) -> dict:
    """The study's summary of one run from the sweep engine's."""
    return {"name": task["name"], "scenario": task["scenario"],
            "controller": task["controller"], "status": result["status"],
            "error": result["error"], "unsafe_reason": result.get("unsafe_reason"),
            "simulated_time": result["simulated_time"] or 0.0,
            "wall_time": result["wall_time"] or 0.0, "cpu_time": result["cpu_time"] or 0.0,
            "metrics": json_safe(result["metrics"])}


def run_all(tasks: list[dict], out: Path, jobs: int, seed: int) -> list[dict]:
    """Runs every task on the sweep engine (:mod:`mfi_drake.tools.sweep.engine`: a local Dask
    cluster of ``jobs`` single-threaded process workers, kernels compiled once before);
    returns the summaries in task order. A task's own ``seed`` wins over ``seed``."""
    from mfi_drake.run.config import load_run_config
    from mfi_drake.tools.sweep.engine import ProgressBar, point_from_config, run_points

    summaries: dict[str, dict] = {}
    points = []
    # Longest runs first so the workers finish together.
    order = sorted(tasks, key=lambda t: -t["duration"] * (1.4 if t["controller"] == "c1" else 1))
    by_name = {t["name"]: t for t in tasks}
    for task in order:
        try:
            config = load_run_config(task["scenario"], overrides=task.get("overrides"),
                                     controller=task["controller"],
                                     seed=task.get("seed", seed), duration=task["duration"])
        except ConfigError as error:  # a run that cannot even be configured is reported
            summaries[task["name"]] = _summary(task, {
                "status": "failed", "error": f"ConfigError: {error}", "simulated_time": 0.0,
                "wall_time": 0.0, "cpu_time": 0.0, "metrics": {}})
            continue
        points.append(point_from_config(task["name"], config))
    results = run_points(points, out, workers=jobs,
                         progress=ProgressBar(len(points), prefix="reproduce"))
    for result in results:
        summaries[result["id"]] = _summary(by_name[result["id"]], result)
    return [summaries[t["name"]] for t in tasks]


# ---------------------------------------------------------------------------------------------
# Report


def _cell(stats, scale: float, spec: str) -> str:
    """``mean (min-max)`` over seeds; one value when every seed agrees or one seed ran."""
    if stats is None:
        return "n/a"
    if stats["seeds"] == 1 or stats["min"] == stats["max"]:
        return fmt(stats["mean"], scale, spec)
    return (f"{fmt(stats['mean'], scale, spec)} ({fmt(stats['min'], scale, spec)}-"
            f"{fmt(stats['max'], scale, spec)})")


def _table(stats: dict, case: str, controllers) -> str:
    header = "| metric | " + " | ".join(controllers) + " |"
    lines = [header, "|---|" + "---|" * len(controllers)]
    for key, label, scale, spec in TABLE_COLUMNS:
        cells = [_cell((stats.get(f"{case}_{c}") or {}).get(key), scale, spec)
                 for c in controllers]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _margin_text(value) -> str:
    return "n/a" if value is None else ("+inf" if math.isinf(value) else f"{value:+.2f}")


def printed_reading_findings(summaries: dict, incline: dict) -> list[dict]:
    """F1-F8 of one seed with C3/C4 replaced by their printed-reading variant runs."""
    swapped = dict(summaries)
    for case in CASES:
        for c in ("c3", "c4"):
            swapped[f"{case}_{c}"] = summaries.get(f"{case}_{c}_printed")
    return [f for f in evaluate_findings(swapped, incline) if f["id"] in
            ("F1", "F2", "F3", "F4", "F5", "F6", "F8")]


def _header_lines(settings: dict, failed: list[dict], unsafe) -> list[str]:
    seeds = settings["seeds"]
    lines = ["# Reproduction of Lin, Chen, Yao (AIM 2021), Sec. IV, in simulation", "",
             f"Command: `{settings['command']}`. Runs: {settings['runs']} "
             f"({settings['completed']} completed) in {settings['wall_time']:.0f} s wall with "
             f"{settings['jobs']} job(s); case1/case2 {settings['case_duration']:g} s, incline "
             f"{settings['incline_duration']:g} s simulated (duration scale "
             f"{settings['duration_scale']:g}), seeds {', '.join(map(str, seeds))}. The runs "
             f"took {settings['cpu_time']:.0f} s of CPU time in all (wall time grows when other "
             "processes share the cores).", ""]
    lines += [f"- **{s['name']} failed**: {s['error']}" for s in failed]
    lines += [f"- **{s['name']} unsafe** (safety monitor): {s.get('unsafe_reason')}"
              for s in unsafe]  # a whole log, evaluated, but beyond what a Panda can do
    if failed or unsafe:
        lines.append("")
    return lines + [
        "Nothing was tuned for this comparison: every run uses the scenario defaults "
        "(`mfi-drake config --scenario NAME`) and the controllers' paper values; the "
        "incline runs set the paper's Fig. 8 target model (`--set "
        + "`, `--set ".join(INCLINE_TARGET_MODEL) + "`). The simulated robot has the "
        "identified joint friction, which no controller models "
        "(`scenario.station.plant.joint_friction`). C3 and C4 see `F_d` from their "
        "detected first contact, ramped in over 1 s (`impedance.force_onset`, "
        "mfi_drake/baselines/impedance.py). Contact metrics use the noise-free normal "
        "contact force with hysteresis (on above 0.5 N, off below 0.05 N); a contact loss "
        "after the first contact is a bounce, the paper's \"second contact\". Each cell "
        f"is the mean over the {len(seeds)} seed(s) and, where they differ, the min-max.", ""]


def _case_lines(stats: dict) -> list[str]:
    titles = {"case1": "Case I (case1, soft surface)", "case2": "Case II (case2, stiffer)"}
    controllers = CASE_CONTROLLERS + ((CLASSIC,) if any(
        f"{case}_{CLASSIC}" in stats for case in CASES) else ())
    lines = []
    for case in CASES:
        lines += [f"## {titles[case]}", "", _table(stats, case, controllers), ""]
    return lines


def _findings_lines(findings: list[dict], seeds) -> list[str]:
    lines = ["## Findings (Sec. IV)", "",
             f"A finding holds when its margin is >= 0 on every seed ({len(seeds)}); the "
             "margin column is the worst seed's, the evidence is that seed's.", ""]
    by_status = {status: [f["id"] for f in findings if f["status"] == status]
                 for status in ("holds", "does not hold", "not evaluated")}
    lines += ["Summary: " + "; ".join(f"{status}: {len(ids)} ({', '.join(ids)})"
                                      for status, ids in by_status.items() if ids) + ".", "",
              "| finding | status | worst-seed margin (seed) | margins per seed |",
              "|---|---|---|---|"]
    for f in findings:
        per_seed = ", ".join(_margin_text(f["margins"][s]) for s in seeds)
        lines.append(f"| {f['id']} | {f['status']} | {_margin_text(f['margin'])} "
                     f"({f['worst_seed']}) | {per_seed} |")
    lines.append("")
    for f in findings:
        lines += [f"- **{f['id']} {f['status'].upper()}**: {f['claim']}. *Criterion*: "
                  f"{f['criterion']}. Seed {f['worst_seed']}: {f['evidence']}", ""]
        for seed, alt in (f.get("printed_anchoring") or {}).items():
            if alt is not None:
                c1 = alt["peak_contact_force_c1"]
                lines += [f"  With the paper's printed anchoring (`replanner.anchor_velocity="
                          f"measured`, seed {seed}): C1's peak case1 {c1['case1']:.1f} N, "
                          f"case2 {c1['case2']:.1f} N; the criterion {alt['status']} (margin "
                          f"{_margin_text(alt['margin'])}).", ""]
    return lines


def _printed_lines(stats: dict, printed: list[dict], seed: int) -> list[str]:
    if not printed:
        return []
    lines = [f"## C3/C4 with the printed reading (F_d from t = 0), seed {seed}", "",
             "`--set impedance.force_onset=start`: the target model (9) as printed in "
             "free space, its equilibrium 100 mm beyond x_d. Shown beside the default "
             "reading, not judged in the summary above.", "",
             "| run | first contact (s) | impact speed (m/s) | free-space RMS (mm) | "
             "peak force (N) | contact losses |", "|---|---|---|---|---|---|"]
    for case in CASES:
        for c in ("c3", "c4"):
            row = stats.get(f"{case}_{c}_printed") or {}
            lines.append(
                f"| {case} {c} | {_cell(row.get('first_contact_time'), 1, '{:.3f}')} | "
                f"{_cell(row.get('impact_speed'), 1, '{:.3f}')} | "
                f"{_cell(row.get('free_space_rms_error'), 1e3, '{:.2f}')} | "
                f"{_cell(row.get('peak_contact_force'), 1, '{:.1f}')} | "
                f"{_cell(row.get('contact_losses'), 1, '{:d}')} |")
    return lines + ["", "Findings under the printed reading: " + "; ".join(
        f"{f['id']} {f['status']} (margin {_margin_text(f['margin'])})" for f in printed)
        + ".", ""]


def _printed_cancellation_lines(by_seed: dict, seed: int) -> list[str]:
    """C1/C2 with :data:`PRINTED_CANCELLATION` beside the defaults, on the first seed."""
    runs = by_seed.get(seed, {})
    suffix = "_printed_cancellation"
    if not any(runs.get(f"{case}_{c}{suffix}") for case in CASES for c in ("c1", "c2")):
        return []
    lines = [f"## C1/C2 with the cancellation as (30) prints it, seed {seed}", "",
             "`" + "`, `".join(f"--set {o}" for o in PRINTED_CANCELLATION) + "`: the "
             "measured force cancelled in full from the first touch and no contact nulling "
             "on the motion axes, the rest as the defaults. Shown beside the defaults, not "
             "judged in the summary above; docs/design/model_reaching.md says why the "
             "defaults differ.", "",
             "| run | peak force (N) | contact losses | steady-state force error (N) | "
             "free-space RMS (mm) | K^_e vs truth, 5 s after contact |",
             "|---|---|---|---|---|---|"]
    for case in CASES:
        for c in ("c1", "c2"):
            for end, label in (("", "default"), (suffix, "as printed")):
                m = (runs.get(f"{case}_{c}{end}") or {}).get("metrics") or {}
                after = (m.get("estimator_error") or {}).get("after_contact") or {}
                lines.append(
                    f"| {case} {c}, {label} | {fmt(m.get('peak_contact_force'))} | "
                    f"{fmt(m.get('contact_losses'), 1, '{:d}')} | "
                    f"{fmt(m.get('steady_state_force_error'), 1, '{:.2f}')} | "
                    f"{fmt(m.get('free_space_rms_error'), 1e3, '{:.2f}')} | "
                    f"{_percent(after.get('Ke_error'))} |")
    return lines + [""]


def _incline_lines(inclines: dict, seeds) -> list[str]:
    lines = ["## Continuous y/z tracking on the incline (Figs. 8, 9)", ""]
    for seed in seeds:
        incline = inclines.get(seed) or {}
        if incline.get("status") != "evaluated":
            lines += [f"Seed {seed}: not evaluated: {incline.get('reason')}.", ""]
            continue
        m, step = incline["metrics"], incline.get("after_step") or {}
        windows = "; ".join(
            f"{label} F_y {w['y']['F_ext_mean']:.2f} / {w['y']['F_d']:.2f}, F_z "
            f"{w['z']['F_ext_mean']:.2f} / {w['z']['F_d']:.2f} N"
            for label, w in incline["force_windows"].items())
        lines += [f"Seed {seed}, c1: first contact {fmt(m.get('first_contact_time'), 1, '{:.3f}')}"
                  f" s, peak normal force {fmt(m.get('peak_contact_force'))} N, contact losses "
                  f"{fmt(m.get('contact_losses'), 1, '{:d}')} ({fmt(step.get('losses'), 1, '{:d}')}"
                  f" after the first force step); mean force / F_d over the last 0.5 s: "
                  f"{windows or 'no window reached'}.", ""]
    return lines


NOTES = [
    "## Notes", "",
    "- C3/C4's reading of `F_d` (mfi_drake/baselines/impedance.py, next to (9)): "
    "from the detected first contact (the RLS estimator's `in_contact` latch, used "
    "as an observer), ramped in by the target model's 1 s smoothstep. The printed "
    "reading (from t = 0) puts (9)'s free-space equilibrium 100 mm beyond x_d: C3 "
    "and C4 then hit the surface at 0.3 m/s at 0.27 s, off the 0-10 mm error axis "
    "of Figs. 5 and 7 and against the paper's common 0.1 m/s approach (table above).",
    "- The simulated robot has the identified joint friction [G]; no controller "
    "models it (`model_reaching.friction_compensation: false`).", ""]


def _impact_lines(first_dir: Path) -> list[str]:
    """The note on first-contact peaks, with each case's drop test read from its c1 run
    (``environment.truth.drop`` of ``run.json``)."""
    drops = []
    for case in ("case1", "case2"):
        try:
            run = json.loads((first_dir / f"{case}_c1" / "run.json").read_text())
            drop = run["environment"]["truth"]["drop"]
            drops.append(f"{case} {drop['peak_force']:.1f} N (restitution "
                         f"{drop['restitution']:.2f}, {1e3 * drop['max_penetration']:.2f} mm)")
        except (OSError, KeyError, TypeError, ValueError):
            continue
    if not drops:
        return []
    return ["- First-contact peaks: every controller meets the surface at about 0.1 m/s. "
            "The passive bound is the drop test (the arm's reflected mass at the tool along "
            "the normal, dropped on the stated material at that speed): "
            + "; ".join(drops) + ". Above it, a peak is the controller's. Findings that "
            "compare peak forces (F1, F5, F9) compare these contacts "
            "(docs/design/contact_world.md, docs/design/c2_case2.md).", ""]


def _percent(value) -> str:
    return "n/a" if value is None or not math.isfinite(value) else f"{100 * value:+.0f} %"


def _estimator_lines(by_seed: dict, seeds) -> list[str]:
    """``K^_e`` along the normal against the local truth and against the stiffness the data
    in the estimator's memory determine (``Ke_data``), per seed: c1's case runs 5 s after
    the first contact and the incline's force plateaus."""
    lines = ["## The estimator against the truth and the data", "",
             "`K^_e` along the normal (c1), against the local slope of the contact law at the "
             "force (truth) and against `Ke_data`, the weighted least-squares fit of the "
             "samples in the RLS memory without the prior (mfi_drake/station/truth.py: "
             "`data_stiffness`). Under a force held constant the data determine the secant of "
             "the loading history, not the local slope.", "",
             "| seed | run | when | K^_e (N/m) | vs truth | Ke_data (N/m) | K^_e vs Ke_data |",
             "|---|---|---|---|---|---|---|"]
    for seed in seeds:
        for name in ("case1_c1", "case2_c1", "incline_c1"):
            run = by_seed.get(seed, {}).get(name) or {}
            errors = (run.get("metrics") or {}).get("estimator_error") or {}
            rows = []
            after = errors.get("after_contact")
            if after and name != "incline_c1":
                rows.append((f"{after['delay']:.0f} s after contact", after["Ke_hat"],
                             after.get("Ke_error"), after.get("Ke_data"),
                             after.get("Ke_error_data")))
            if name == "incline_c1":
                for plateau in errors.get("force_plateaus") or []:
                    if plateau.get("force", 0.0) > 0.0:
                        rows.append((f"plateau {plateau['force']:.1f} N, to "
                                     f"{plateau['end']:.1f} s", plateau["Ke_hat"],
                                     plateau.get("Ke_error"), plateau.get("Ke_data"),
                                     plateau.get("Ke_error_data")))
            for when, K_hat, error, K_data, error_data in rows:
                data = "n/a" if K_data is None or not math.isfinite(K_data) else f"{K_data:.0f}"
                lines.append(f"| {seed} | {name} | {when} | {K_hat:.0f} | {_percent(error)} "
                             f"| {data} | {_percent(error_data)} |")
    return lines + [""]


def _figure_lines(figures: list[str], seed: int) -> list[str]:
    return (["## Figures", "", f"The first seed's ({seed}) runs.", ""]
            + [f"![{name}](figures/{name})" for name in figures if name.endswith(".png")]
            + ["", "Figures are also saved as SVG. Regenerate them with "
               f"`python -m mfi_drake.tools.reproduce.figures DIR/runs/seed{seed} "
               "DIR/figures_again`.", ""])


def write_report(out: Path, settings: dict, stats: dict, findings: list[dict],
                 inclines: dict, figures: list[str], printed: list[dict],
                 failed: list[dict], unsafe: list[dict] = (), by_seed: dict | None = None
                 ) -> None:
    """``out/REPORT.md``: the settings, the tables per case, the findings, the printed reading,
    the incline, the estimator (``by_seed``: ``{seed: {base name: summary}}``), the notes
    and the figures."""
    seeds = settings["seeds"]
    lines = (_header_lines(settings, failed, unsafe) + _case_lines(stats)
             + _findings_lines(findings, seeds) + _printed_lines(stats, printed, seeds[0])
             + _printed_cancellation_lines(by_seed or {}, seeds[0])
             + _incline_lines(inclines, seeds) + _estimator_lines(by_seed or {}, seeds)
             + NOTES + _impact_lines(out / "runs" / f"seed{seeds[0]}")
             + _figure_lines(figures, seeds[0]))
    (out / "REPORT.md").write_text("\n".join(lines))


def reproduce(out: Path, duration_scale: float = 1.0, jobs: int = 2, seeds=DEFAULT_SEEDS,
              command: str = "mfi-drake reproduce", classic: bool = False,
              variants: bool = True, only=None) -> dict:
    """Runs the study into ``out`` (must be new or empty); returns metrics.json's content.
    ``only`` (base names, e.g. ``["case2_c3"]``) keeps a subset of the runs (tests, quick
    looks); the findings without their runs are then not evaluated."""
    start = time.perf_counter()
    seeds = list(seeds)
    tasks = planned_runs(duration_scale, classic, seeds, variants)
    if only is not None:
        tasks = [t for t in tasks if t["base"] in set(only)]
    out.mkdir(parents=True, exist_ok=True)
    summaries_list = run_all(tasks, out, jobs, seeds[0])
    by_seed: dict[int, dict] = {s: {} for s in seeds}
    for task, summary in zip(tasks, summaries_list, strict=True):
        by_seed[task["seed"]][task["base"]] = summary
    from mfi_drake.tools.reproduce import figures as figures_module

    first_dir = out / "runs" / f"seed{seeds[0]}"
    figure_paths = figures_module.make_all_figures(figures_module.load_runs(first_dir),
                                                   out / "figures")
    inclines, per_seed_findings = {}, {}
    for seed in seeds:
        runs_dir = out / "runs" / f"seed{seed}"
        incline = incline_summary(runs_dir, by_seed[seed])
        incline["control_c2"] = incline_summary(runs_dir, by_seed[seed], "incline_c2")
        inclines[seed] = incline
        per_seed_findings[seed] = evaluate_findings(by_seed[seed], incline)
    findings = aggregate_findings(per_seed_findings)
    printed = (printed_reading_findings(by_seed[seeds[0]], inclines[seeds[0]])
               if variants else [])
    names = sorted({t["base"] for t in tasks})
    stats = metric_statistics(by_seed, [key for key, *_ in TABLE_COLUMNS], names)
    settings = {"command": command, "duration_scale": duration_scale, "jobs": jobs,
                "seeds": seeds, "case_duration": CASE_DURATION * duration_scale,
                "incline_duration": INCLINE_DURATION * duration_scale, "runs": len(tasks),
                # runs whose log is whole (completed or unsafe), and of them the unsafe ones
                "completed": sum(s["status"] in FINISHED for s in summaries_list),
                "unsafe": sum(s["status"] == "unsafe" for s in summaries_list),
                "cpu_time": sum(s["cpu_time"] for s in summaries_list),
                "wall_time": time.perf_counter() - start}
    failed = [s for s in summaries_list if s["status"] not in FINISHED]
    unsafe = [s for s in summaries_list if s["status"] == "unsafe"]
    metrics = json_safe({"settings": settings, "runs": {s["name"]: s for s in summaries_list},
                          "tables": stats, "findings": findings,
                          "findings_by_seed": {str(s): f for s, f in per_seed_findings.items()},
                          "printed_reading_findings": printed,
                          "incline": {str(s): v for s, v in inclines.items()},
                          "figures": [p.name for p in figure_paths]})
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    write_report(out, settings, stats, findings, inclines, [p.name for p in figure_paths],
                 printed, failed, unsafe, by_seed)
    return metrics


# ---------------------------------------------------------------------------------------------
# CLI


def _cmd_reproduce(args) -> int:
    out = Path(args.out)
    scale = args.duration_scale
    if not (math.isfinite(scale) and 0.0 < scale <= 10.0):
        raise ConfigError("--duration-scale", f"must be in (0, 10] (got {scale:g})")
    if args.jobs < 1:
        raise ConfigError("--jobs", f"must be >= 1 (got {args.jobs})")
    if args.seed is not None and args.seeds is not None:
        raise ConfigError("--seed", "give --seed or --seeds, not both")
    if args.seed is not None:
        if args.seed < 0:
            raise ConfigError("--seed", f"must be >= 0 (got {args.seed})")
        seeds = [args.seed]
    else:
        seeds = parse_seeds(args.seeds) if args.seeds is not None else list(DEFAULT_SEEDS)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConfigError("--out", f"{out} exists and is not empty; results are never "
                                   "overwritten: choose a new directory")
    command = "mfi-drake reproduce " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else \
        f"mfi-drake reproduce --out {out}"
    metrics = reproduce(out, scale, args.jobs, seeds, command=command,
                        classic=args.with_classic, variants=not args.no_variants)
    settings = metrics["settings"]
    print(f"{settings['completed']}/{settings['runs']} runs completed ({settings['unsafe']} "
          f"unsafe) in {settings['wall_time']:.0f} s; wrote {out}/metrics.json, "
          f"{out}/REPORT.md and {len(metrics['figures'])} figure files")
    for finding in metrics["findings"]:
        print(f"  {finding['id']} {finding['status']} (worst-seed margin "
              f"{_margin_text(finding['margin'])}): {finding['claim']}")
    return EXIT_OK if settings["completed"] == settings["runs"] else EXIT_FAIL


def add_subcommand(subparsers) -> None:
    """Registers ``reproduce`` (see the module docstring)."""
    parser = subparsers.add_parser(
        "reproduce", help="run the paper's comparison (c1-c4, case1/case2, incline) and report")
    parser.add_argument("--out", required=True, help="new folder for runs, figures and report")
    parser.add_argument("--duration-scale", type=float, default=1.0,
                        help=f"multiplies the durations ({CASE_DURATION:g} s per case run, "
                             f"{INCLINE_DURATION:g} s incline); default 1")
    parser.add_argument("--jobs", type=int, default=2,
                        help="runs in parallel: Dask workers of the local cluster (default 2)")
    parser.add_argument("--seeds", default=None,
                        help="seeds, A:B (B excluded), S or S1,S2,...; default 0:5")
    parser.add_argument("--seed", type=int, default=None, help="one seed (same as --seeds S)")
    parser.add_argument("--with-classic", action="store_true",
                        help="also run Franka's example impedance law (impedance_classic) on "
                             "case1 and case2 and add it to the tables")
    parser.add_argument("--no-variants", action="store_true",
                        help="skip the first seed's variant runs (C3/C4 printed reading, C1 "
                             "printed anchoring, C1/C2 with the contact options)")
    parser.set_defaults(func=_cmd_reproduce)
