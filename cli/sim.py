"""``mrrctl sim NAME``: run one scenario offline (plant and controller in this process) and print
its metrics per (assembly, controller), among them eq. 22 checked against the simulated error (how
often ||xi|| was outside the bound, and the bound over ||xi||); ``--out DIR`` also writes the
scenario's figures."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from shared.core.errors import InputError
from shared.runtime.motion import list_scenarios
from shared.sim.simulation import MAX_DELAY_CYCLES, Scenario, SimulationResult, load_scenario, metrics, run_scenario

TABLE_COLUMNS = (("rms_error_rad", "RMS ‖e‖ rad"), ("max_error_rad", "max ‖e‖ rad"),
                 ("rms_error_after_disturbance_rad", "RMS after dist."), ("torque_rms_nm", "RMS τ N m"),
                 ("torque_highfreq_rms_nm", "HF RMS τ N m"), ("kappa_final", "κ_C final"),
                 ("psd_in_band_fraction", "PSD in band"), ("rate_limited_fraction", "rate-limited"),
                 ("xi_outside_bound_fraction", "ξ out of bound"),
                 ("xi_outside_after_transient_fraction", "… after transient"),
                 ("xi_bound_over_norm_min", "bound / ‖ξ‖ min"), ("xi_bound_void_fraction", "bound void"),
                 ("realtime_factor", "realtime ×"))


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "sim", help="run a simulation scenario offline and print its metrics",
        description="Run every (assembly, controller) of a scenario with the MuJoCo plant and the "
                    f"controller in one process. Shipped scenarios: {', '.join(list_scenarios())}.")
    p.add_argument("scenario", metavar="NAME", help="scenario name (deploy/scenarios/NAME.json) or JSON path")
    p.add_argument("--duration", type=float, metavar="S", help="simulated seconds (default: the scenario's)")
    p.add_argument("--seed", type=int, metavar="N", help="seed of the model error, sensor noise and Monte Carlo")
    p.add_argument("--delay-cycles", type=int, default=0, metavar="K",
                   help="apply each command K control periods after its state (default 0, as the paper "
                        "simulated; on the bus a command arrives up to one period late)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.add_argument("--out", type=Path, metavar="DIR", help="also write the scenario's PNG figures here")
    p.add_argument("--record", type=Path, metavar="OUT.mcap",
                   help="also write every run's state, command and diagnostics channels to MCAP, with the "
                        "live view's (Foxglove: the layout deploy/foxglove/mrrctl.json opens it)")


def finite_or_none(x):
    """JSON has no NaN or infinity: those become null (recursively)."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: finite_or_none(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [finite_or_none(v) for v in x]
    return x


def run_records(results: list[SimulationResult]) -> list[dict]:
    return [finite_or_none({"assembly": r.assembly, "controller": r.controller, **metrics(r)}) for r in results]


def check_arguments(args) -> None:
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise InputError("--duration", f"must be a positive number of seconds, got {args.duration}")
    if args.seed is not None and args.seed < 0:
        raise InputError("--seed", f"must not be negative, got {args.seed}")


def simulate(scenario: Scenario, args, progress=None, delay_cycles: int | None = None,
             figures: bool = True) -> tuple[list[SimulationResult], list[Path]]:
    """The scenario's runs (``delay_cycles`` defaults to the arguments'), and their figures in
    ``args.out`` if it is given and ``figures`` is true."""
    delay = args.delay_cycles if delay_cycles is None else delay_cycles
    results = run_scenario(scenario, duration_s=args.duration, seed=args.seed, delay_cycles=delay, progress=progress)
    written = []
    if args.out is not None and figures:
        from .figures import write_figures  # matplotlib only when figures are asked for
        written = write_figures(scenario, results, args.out)
    return results, written


def _cell(v) -> str:
    if v is None:
        return "-"
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def table(records: list[dict]) -> str:
    head = ["assembly", "controller"] + [label for _, label in TABLE_COLUMNS]
    rows = [[r["assembly"], r["controller"]] + [_cell(r[key]) for key, _ in TABLE_COLUMNS] for r in records]
    widths = [max(len(str(x)) for x in col) for col in zip(head, *rows)]
    return "\n".join("  ".join(str(x).ljust(w) for x, w in zip(line, widths)) for line in [head] + rows)


def run(args) -> int:
    check_arguments(args)
    if not 0 <= args.delay_cycles <= MAX_DELAY_CYCLES:
        raise InputError("--delay-cycles", f"must be in 0..{MAX_DELAY_CYCLES}, got {args.delay_cycles}")
    if args.record is not None and (args.record.suffix != ".mcap" or not args.record.parent.is_dir()):
        raise InputError("--record", f"{str(args.record)!r} must end in .mcap, in an existing directory")
    scenario = load_scenario(args.scenario)
    results, figures = simulate(scenario, args)
    if args.record is not None:
        from services.telemetry.recording import record_scenario  # mcap only when a recording is asked for
        record_scenario(args.record, scenario, results, args.seed)
    records = run_records(results)
    duration = scenario.duration_s if args.duration is None else args.duration
    if args.json:
        print(json.dumps({"scenario": scenario.name, "duration_s": duration, "seed": args.seed,
                          "delay_cycles": args.delay_cycles,
                          "runs": records, "figures": [str(p) for p in figures],
                          "recording": None if args.record is None else str(args.record)}))
    else:
        print(f"scenario {scenario.name}: {duration:g} s simulated per run")
        print(table(records))
        for p in figures:
            print(f"figure: {p}")
        if args.record is not None:
            print(f"recording: {args.record}")
    sys.stdout.flush()
    return 0
