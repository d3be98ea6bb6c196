"""``mrrctl paper --out DIR``: the paper's four simulation scenarios at full length through the
deployed path, with the command applied at once and one period late, their figures, Fig. 3 (the
lambda_M Monte Carlo, 100 runs of 10,000 configurations by default), the two PSD estimators of the
tuner side by side (``tuner_psd`` "paper" and "welch", robust runs at delay 0), and ``DIR/report.md``
with the metrics and, per claim of the paper and delay, whether these runs support it."""
from __future__ import annotations

import argparse
import datetime
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from shared.control.controller import make_deployment
from shared.control.gains import inertia_eigenvalue_samples
from shared.control.tuner import TUNER_PSD, WELCH_BATCHES
from shared.core.errors import InputError
from shared.model.assembly import load_assembly
from shared.model.robot import build_model
from shared.sim.simulation import PRE_DISTURBANCE_S, PSD_SETTLING_S, load_scenario

from .sim import check_arguments, run_records, simulate

SCENARIOS = ("paper-assemblies", "paper-payload-disturbance", "paper-alternative", "panda")
DELAYS = (0, 1)  # command delays in control periods: as the paper simulated, and as on the bus
# what "clearly" and "a few seconds" mean in the claims below
CLEARLY_BELOW = 0.8  # at most this fraction of the baseline's value
CLEARLY_ABOVE = 2.0  # at least this multiple of the proposed controller's value
FEW_SECONDS = 5.0
MOST_OF_THE_TIME = 0.5  # "most of the time": in more than half of the tuner updates after PSD_SETTLING_S
NEVER = 0.01  # "never below": in at most 1 % of the cycles (kappa_C itself, before the floor of eq. 27)
ESTIMATOR_SCENARIOS = ("paper-payload-disturbance", "panda")  # tuner_psd "paper" vs "welch"
ESTIMATOR_TARGET = 0.8  # max PSD_m in the band in this share of the updates after it first enters
# simulated seconds of the estimator runs where the scenario's own length never reaches the band: on the
# Panda, kappa_C from 40 at lambda 0.0025 needs about 200 s (its torque-rate limit makes the PSD grow
# about as kappa_C, not kappa_C^2); None: the scenario's length
ESTIMATOR_DURATION_S = {"paper-payload-disturbance": None, "panda": 320.0}
FIG3_ASSEMBLY = "paper-5"  # the paper's Fig. 3 is of a 6-joint assembly


@dataclass(frozen=True)
class Claim:
    number: int
    text: str
    holds: bool | None  # None: its scenario was not run
    evidence: str


def _by(records: list[dict], assembly: str | None = None) -> dict[str, dict]:
    return {r["controller"]: r for r in records if assembly is None or r["assembly"] == assembly}


def _fmt(x) -> str:
    return "n/a" if x is None else f"{x:.4g}"


def claim_assemblies(records: list[dict]) -> tuple[bool, str]:
    notes, ok = [], True
    for name in dict.fromkeys(r["assembly"] for r in records):
        c = _by(records, name)
        better = c["robust"]["rms_error_rad"] < c["id_pid"]["rms_error_rad"]
        ok &= better
        notes.append(f"{name}: {_fmt(c['robust']['rms_error_rad'])} vs {_fmt(c['id_pid']['rms_error_rad'])} rad"
                     + ("" if better else " (NOT below)"))
    return ok, "RMS ‖e‖ robust vs ID-PID — " + "; ".join(notes)


def claim_disturbance(records: list[dict]) -> tuple[bool, str]:
    c = _by(records)
    rob, pid = c["robust"], c["id_pid"]
    keys = ("rms_error_before_disturbance_rad", "rms_error_after_disturbance_rad")
    below = [rob[k] is not None and pid[k] is not None and rob[k] <= CLEARLY_BELOW * pid[k] for k in keys]
    recovery = rob["recovery_time_s"]
    recovered = recovery is not None and recovery <= FEW_SECONDS
    return all(below) and recovered, (
        f"RMS ‖e‖ in the {PRE_DISTURBANCE_S:g} s before the step: robust {_fmt(rob[keys[0]])} vs ID-PID {_fmt(pid[keys[0]])} rad"
        f" ({'≤' if below[0] else 'NOT ≤'} {CLEARLY_BELOW:g}×); after it: {_fmt(rob[keys[1]])} vs {_fmt(pid[keys[1]])}"
        f" rad ({'≤' if below[1] else 'NOT ≤'} {CLEARLY_BELOW:g}×); robust back within 1.5× its pre-step level "
        f"after {_fmt(recovery)} s (needs ≤ {FEW_SECONDS:g} s; ID-PID {_fmt(pid['recovery_time_s'])} s)")


def claim_tuning(records: list[dict], kappa_init: float) -> tuple[bool, str]:
    rob = _by(records)["robust"]
    rises = rob["kappa_max"] is not None and rob["kappa_max"] > kappa_init
    band = rob["psd_in_band_fraction"]
    in_band = band is not None and band > MOST_OF_THE_TIME
    below = rob["kappa_floor_active_fraction"]  # kappa_C < 1 + ||rho||: the floor of eq. 27 applied
    floor = below is not None and below <= NEVER
    return rises and in_band and floor, (
        f"κ_C {kappa_init:g} → max {_fmt(rob['kappa_max'])}, final {_fmt(rob['kappa_final'])}"
        f" ({'rises' if rises else 'does NOT rise'}); max PSD_m in band in {_fmt(band)} of the tuner updates after"
        f" {PSD_SETTLING_S:g} s (\"most of the time\": more than {MOST_OF_THE_TIME:g}); κ_C itself below 1 + ‖ρ‖ in"
        f" {_fmt(below)} of the cycles (\"never\": at most {NEVER:g}; there the floor of eq. 27 applied, κ_eff − (1 +"
        f" ‖ρ‖) ≥ {_fmt(rob['kappa_eff_min_margin'])} by construction)")


def claim_panda_tuning(records: list[dict]) -> tuple[bool, str]:
    rob = _by(records)["robust"]
    above, down = rob["psd_above_band_updates"], rob["kappa_down_when_psd_above_fraction"]
    holds = bool(above) and down is not None and down > MOST_OF_THE_TIME
    return holds, (f"{_fmt(above)} tuner updates with max PSD_m above the band; κ_C came down after "
                   f"{_fmt(down)} of them (needs some, and more than {MOST_OF_THE_TIME:g}: most of them); κ_C "
                   f"{_fmt(rob['kappa_max'])} at most, {_fmt(rob['kappa_final'])} at the end")


def claim_alternative(records: list[dict]) -> tuple[bool, str]:
    c = _by(records)
    rob, cla = c["robust"], c["classical"]
    ratio = cla["torque_highfreq_rms_nm"] / rob["torque_highfreq_rms_nm"]
    return ratio >= CLEARLY_ABOVE, (
        f"torque RMS above the PSD cut-off: classical {_fmt(cla['torque_highfreq_rms_nm'])} vs robust "
        f"{_fmt(rob['torque_highfreq_rms_nm'])} N m ({ratio:.3g}×, needs ≥ {CLEARLY_ABOVE:g}×); total torque RMS "
        f"{_fmt(cla['torque_rms_nm'])} vs {_fmt(rob['torque_rms_nm'])} N m")


def claim_panda(records: list[dict]) -> tuple[bool, str]:
    c = _by(records)
    rob, pid = c["robust"], c["id_pid"]
    overall = rob["rms_error_rad"] < pid["rms_error_rad"]
    late = [rob["rms_error_per_joint_rad"][i] <= CLEARLY_BELOW * pid["rms_error_per_joint_rad"][i] for i in (5, 6)]
    joints = ", ".join(f"j{i + 1} {_fmt(rob['rms_error_per_joint_rad'][i])} vs {_fmt(pid['rms_error_per_joint_rad'][i])}"
                       for i in range(len(pid["rms_error_per_joint_rad"])))
    return overall and all(late), (
        f"RMS ‖e‖ robust {_fmt(rob['rms_error_rad'])} vs ID-PID {_fmt(pid['rms_error_rad'])} rad; per joint (rad): "
        f"{joints}; joints 6 and 7 {'both' if all(late) else 'NOT both'} ≤ {CLEARLY_BELOW:g}× ID-PID")


def evaluate_claims(records: dict[str, list[dict]], kappa_init: dict[str, float]) -> list[Claim]:
    """The paper's claims, judged from the metrics of the runs (None where the scenario is missing)."""
    specs = [
        (1, "Robust RMS error below ID-PID's for every one of the 6 assemblies (Fig. 6).",
         "paper-assemblies", claim_assemblies),
        (2, "With payload and disturbance the robust error is clearly below ID-PID's before and after 25 s, "
            "and back near its pre-disturbance level within a few seconds (Figs. 7-8).",
         "paper-payload-disturbance", claim_disturbance),
        (3, "κ_C rises from 40 and then holds max PSD_m inside the band most of the time; κ_C is never below "
            "1 + ‖ρ‖ (Fig. 9).", "paper-payload-disturbance",
         lambda r: claim_tuning(r, kappa_init["paper-payload-disturbance"])),
        (4, "The classical robust controller commands clearly larger (high-frequency) torques (Fig. 10).",
         "paper-alternative", claim_alternative),
        (5, "Panda: robust beats ID-PID, notably on joints 6-7 (Fig. 11).", "panda", claim_panda),
        (6, "Panda: κ_C comes down when the high-frequency power (max PSD_m) rises above the band (Fig. 12).",
         "panda", claim_panda_tuning),
    ]
    claims = []
    for number, text, scenario, judge in specs:
        if scenario not in records:
            claims.append(Claim(number, text, None, f"scenario {scenario} not run"))
            continue
        holds, evidence = judge(records[scenario])
        limited = max(r["rate_limited_fraction"] for r in records[scenario])
        claims.append(Claim(number, text, bool(holds), f"{evidence}; torque-rate limit binding in at most "
                                                       f"{_fmt(limited)} of any run's cycles"))
    return claims


REPORT_COLUMNS = (("rms_error_rad", "RMS ‖e‖ [rad]"), ("max_error_rad", "max ‖e‖ [rad]"),
                  ("rms_error_before_disturbance_rad", "RMS before dist."),
                  ("rms_error_after_disturbance_rad", "RMS after dist."), ("recovery_time_s", "recovery [s]"),
                  ("torque_rms_nm", "RMS τ [N m]"), ("torque_highfreq_rms_nm", "HF RMS τ [N m]"),
                  ("kappa_final", "κ_C final"), ("psd_in_band_fraction", "PSD in band"),
                  ("saturated_fraction", "saturated"), ("rate_limited_fraction", "rate-limited"),
                  ("realtime_factor", "realtime ×"))


def estimator_lines(estimators: list[tuple[str, str, float, dict]]) -> list[str]:
    """The tuner's two PSD estimators side by side: (scenario, tuner_psd, seconds, robust record) each."""
    lines = ["## The tuner's PSD estimator (`tuner_psd`)", "",
             "Robust runs at delay 0, the same λ and band. \"paper\": the periodogram of each 128-sample batch "
             f"(eq. 29); \"welch\": at the same update rate, the last {WELCH_BATCHES} batches in "
             f"{2 * WELCH_BATCHES - 1} half-overlapping Hamming segments, averaged (shared/control/tuner.py). "
             f"Target: max PSD_m in the band in ≥ {ESTIMATOR_TARGET:g} of the updates after it first enters. "
             "The Panda's runs are longer than its scenario: in 60 s κ_C does not bring its PSD into the band with either estimator.",
             "", "| scenario | tuner_psd | simulated [s] | in band after entry | in band after 5 s | κ_C final | "
             "RMS ‖e‖ [rad] | target |", "|---|---|---|---|---|---|---|---|"]
    for name, psd, seconds, r in estimators:
        after = r["psd_in_band_after_entry_fraction"]
        met = "never entered" if after is None else ("met" if after >= ESTIMATOR_TARGET else "**not met**")
        lines.append(f"| {name} | {psd} | {seconds:g} | {_fmt(after)} | {_fmt(r['psd_in_band_fraction'])} | "
                     f"{_fmt(r['kappa_final'])} | {_fmt(r['rms_error_rad'])} | {met} |")
    if any(r["psd_in_band_after_entry_fraction"] is None or r["psd_in_band_after_entry_fraction"] < ESTIMATOR_TARGET
           for _, psd, _, r in estimators if psd == "welch"):
        lines += ["", "Where \"welch\" misses the target the estimate is calm but the level itself moves: see "
                      "shared/control/tuner.py for what was measured."]
    return lines + [""]


def xi_lines(sections: list[tuple], factors: dict[str, dict]) -> list[str]:
    """The ultimate bound (docs/guarantee.md) against the robust runs at delay 0, and each scenario's design
    verdicts (``factors``: per assembly, ``bound_factors``: the deployment's guarantee)."""
    lines = ["## The ultimate bound on ‖ξ‖ (docs/guarantee.md)", "",
             "Per cycle: √(λ_max(P)/λ_min(P)) (c + √(c² + λ_min(Q) r)) / λ_min(Q), r = (‖ρ‖ + κ_eff ν)² / (2 κ_eff λ_m), "
             "void (not counted) where its premise fails: the command saturated or rate-limited, a payload or a "
             "disturbance beyond disturbance_bound, the measurement noise outside its ±k σ band. ξ = (∫e, e, ė) with "
             "the true e, ė.", "",
             "| scenario | assembly | max ‖ξ‖ | max bound | min bound / ‖ξ‖ | ‖ξ‖ outside | void | κ_C < 1 + ‖ρ×10‖ |",
             "|---|---|---|---|---|---|---|---|"]
    for scenario, _, delay, records, _ in sections:
        if delay != 0:
            continue
        for r in records:
            if r["controller"] == "robust":
                lines.append(f"| {scenario.name} | {r['assembly']} | {_fmt(r['xi_norm_max'])} | "
                             f"{_fmt(r['xi_bound_max'])} | {_fmt(r['xi_bound_over_norm_min'])} | "
                             f"{_fmt(r['xi_outside_bound_fraction'])} | {_fmt(r['xi_bound_void_fraction'])} | "
                             f"{_fmt(r['kappa_floor_x10_fraction'])} |")
    lines += ["", "The design's verdicts per deployment (mu: the coupling of the robust term's loop; the sampled loop "
              "checked at delays 0 and 1 over κ in [1, max(κ_max, 1 + max ‖ρ‖)]; eq. 22's number is the paper's "
              "formula, not a bound: its step ‖ξ‖ ≤ ‖z‖ / σ_min(BᵀP) fails on the null space of BᵀP):", "",
              "| assembly | μ | κ_max coupled | κ_max decoupled | radius delay 0 / 1 | gain margin | bound | noise floor "
              "| κ minimising | the paper's formula (eq. 22) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, g in factors.items():
        sampled = g["sampled"]
        radius = " / ".join(f"{r:.6f}" for r in sampled["spectral_radius"].values())
        lines.append(f"| {name} | {_fmt(g['mu'])} | {_fmt(g['kappa_max'])} | {_fmt(g['kappa_max_decoupled'])} | "
                     f"{radius} | {_fmt(sampled['gain_margin'])} | {_fmt(g['xi_bound'])} | "
                     f"{_fmt(g['xi_bound_noise_floor'])} | {_fmt(g['kappa_best'])} | {_fmt(g['paper_formula_eq22'])} |")
    return lines + ["", "The bound is valid but loose: √cond(P) is large (P weighs ∫e, e and ė very differently), "
                        "λ_min(Q) small, and the noise terms grow with κ.", ""]


def bound_factors(scenario) -> dict:
    """The design's guarantee for the scenario's first assembly, as ``xi_lines`` shows it."""
    return make_deployment(build_model(scenario.assemblies[0]), scenario.control).guarantee


def report_markdown(sections: list[tuple], claims: dict[int, list[Claim]], seed, out_dir: Path,
                    estimators: list[tuple[str, str, float, dict]] = (),
                    fig3: tuple[Path, int, int, float] | None = None, factors: dict[str, dict] | None = None) -> str:
    """``sections``: (scenario, duration_s, delay_cycles, records, figure paths) per run of a scenario;
    ``claims``: the claims judged per command delay; ``estimators``: see ``estimator_lines``;
    ``fig3``: (figure, runs, samples per run, seconds it took); ``factors``: see ``xi_lines``."""
    delays = sorted(claims)
    lines = ["# mrrctl: the paper's simulations (Nainer & Giusti, RA-L 2022, Sec. IV-V)", "",
             f"Generated by `mrrctl paper` on {datetime.datetime.now().isoformat(timespec='seconds')}"
             f" (seed: {'scenario default' if seed is None else seed}). Errors use the true joint positions; "
             "the controllers see only the noisy measurements.", "",
             "The robust controller runs with one constant P per deployment (Q_i = m_i Q_unit, m_i the Monte Carlo "
             "minimum of M0_ii) and the noise-aware ρ (the friction mismatch enclosed for true velocities within "
             "±4 σ_q̇ of the measured one, Coulomb reversals included), as deployed.", "",
             "Every run goes through the deployed path: the control cycle that the controller service runs "
             "(`shared.runtime.cycle`, with each module's torque-rate limit inside the controller step, so that the "
             "tuner measures the torque applied) and the plant's command gate (`shared.runtime.safety`). "
             "Delay 0 applies each command in the period of its state, as the paper simulated; delay 1 applies it "
             "one period later, as on the bus, where a command arrives up to one period after its state. The IMPROV "
             "modules give no torque-rate limit (unlimited; the torque limits apply); the Panda's is 1,000 N·m/s "
             "per joint (Franka's).", "", "## Claims", "",
             "| # | claim | " + " | ".join(f"delay {d}" for d in delays) + " | evidence (delay "
             + f"{delays[0]}) |", "|---|---|" + "---|" * len(delays) + "---|"]
    for k, c in enumerate(claims[delays[0]]):
        verdicts = []
        for d in delays:
            holds = claims[d][k].holds
            verdicts.append("not run" if holds is None else ("yes" if holds else "**no**"))
        lines.append(f"| {c.number} | {c.text} | " + " | ".join(verdicts) + f" | {c.evidence} |")
    for d in delays[1:]:
        lines += ["", f"Evidence at delay {d}:", ""]
        lines += [f"- claim {c.number}: {c.evidence}" for c in claims[d]]
    lines += [""]
    if factors is not None:
        lines += xi_lines(sections, factors)
    if estimators:
        lines += estimator_lines(estimators)
    if fig3 is not None:
        path, runs, samples, seconds = fig3
        lines += [f"## Fig. 3: the λ_M Monte Carlo ({FIG3_ASSEMBLY})", "",
                  f"{runs} Monte Carlo runs of {samples:,} random configurations each ({runs * samples:,} mass "
                  f"matrices, {seconds:.1f} s here).", "", f"![fig3]({path.relative_to(out_dir).as_posix()})", ""]
    lines += ["## Metrics per run", ""]
    for scenario, duration, delay, records, figures in sections:
        lines += [f"### {scenario.name}, delay {delay} ({duration:g} s per run)", "", scenario.description, "",
                  "| assembly | controller | " + " | ".join(label for _, label in REPORT_COLUMNS) + " |",
                  "|---|---|" + "---|" * len(REPORT_COLUMNS)]
        for r in records:
            lines.append(f"| {r['assembly']} | {r['controller']} | "
                         + " | ".join(_fmt(r[key]) if r[key] is not None else "–" for key, _ in REPORT_COLUMNS) + " |")
        lines.append("")
        for p in figures:
            lines += [f"![{p.stem}]({p.relative_to(out_dir).as_posix()})", ""]
    return "\n".join(lines)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "paper", help="run the paper's four simulation scenarios and write a report",
        description=f"Run {', '.join(SCENARIOS)} at full length, write their figures and report.md to DIR.")
    p.add_argument("--out", type=Path, metavar="DIR", required=True, help="directory for report.md and the figures")
    p.add_argument("--duration", type=float, metavar="S",
                   help="simulated seconds per run for every scenario (default: each scenario's full length)")
    p.add_argument("--seed", type=int, metavar="N", help="seed of the model error, sensor noise and Monte Carlo")
    p.add_argument("--mc-runs", type=int, default=100, metavar="N", help="Fig. 3: Monte Carlo runs (default 100)")
    p.add_argument("--mc-samples", type=int, default=10_000, metavar="N",
                   help="Fig. 3: configurations per run (default 10,000)")


def run(args) -> int:
    check_arguments(args)
    if args.mc_runs < 1 or args.mc_samples < 1:
        raise InputError("--mc-runs/--mc-samples", f"must be positive, got {args.mc_runs}, {args.mc_samples}")
    scenarios = [load_scenario(name) for name in SCENARIOS]
    durations = [s.duration_s if args.duration is None else args.duration for s in scenarios]
    total = len(DELAYS) * sum(d * len(s.assemblies) * len(s.controllers) for s, d in zip(scenarios, durations))
    sections = []
    with tqdm(total=math.ceil(total), unit="sim s", desc="mrrctl paper") as bar:
        for delay in DELAYS:
            for scenario, duration in zip(scenarios, durations):
                done = {}

                def progress(label, seconds, done=done, name=f"{scenario.name} delay {delay}"):
                    bar.set_postfix_str(f"{name} {label}")
                    bar.update(seconds - done.get(label, 0.0))
                    done[label] = seconds

                results, figures = simulate(scenario, args, progress, delay_cycles=delay, figures=delay == 0)
                sections.append((scenario, duration, delay, run_records(results), figures))
    estimators = []
    for scenario, duration in ((s, d) for s, d in zip(scenarios, durations) if s.name in ESTIMATOR_SCENARIOS):
        longer = ESTIMATOR_DURATION_S[scenario.name] if args.duration is None else None
        run_args = args if longer is None else argparse.Namespace(**{**vars(args), "duration": longer})
        for psd in TUNER_PSD:
            if psd == "paper" and longer is None:  # the scenario's own robust run at delay 0
                record = next(r for s, _, d, recs, _ in sections if s is scenario and d == 0 for r in recs
                              if r["controller"] == "robust")
            else:
                one = replace(scenario, controllers=("robust",), control=replace(scenario.control, tuner_psd=psd))
                record = run_records(simulate(one, run_args, delay_cycles=0, figures=False)[0])[0]
            estimators.append((scenario.name, psd, longer or duration, record))
    factors = {s.assemblies[0].name: bound_factors(s) for s in scenarios if s.name in ESTIMATOR_SCENARIOS}
    from .figures import write_monte_carlo
    start = time.perf_counter()
    model = build_model(load_assembly(FIG3_ASSEMBLY))
    curves = np.array([np.maximum.accumulate(inertia_eigenvalue_samples(model, args.mc_samples, seed))
                       for seed in range(args.mc_runs)])
    fig3 = (write_monte_carlo(curves, FIG3_ASSEMBLY, args.out), args.mc_runs, args.mc_samples,
            time.perf_counter() - start)
    kappa_init = {s.name: s.control.kappa_init for s in scenarios}
    claims = {delay: evaluate_claims({s.name: recs for s, _, d, recs, _ in sections if d == delay}, kappa_init)
              for delay in DELAYS}
    args.out.mkdir(parents=True, exist_ok=True)
    report = args.out / "report.md"
    report.write_text(report_markdown(sections, claims, args.seed, args.out, estimators, fig3, factors))
    for delay in DELAYS:
        for c in claims[delay]:
            verdict = "not run" if c.holds is None else ("supported" if c.holds else "NOT supported")
            print(f"claim {c.number} (delay {delay}): {verdict}")
    print(f"report: {report}")
    return 0
