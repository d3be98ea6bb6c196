"""Offline simulator, scenarios, metrics and the sim / paper CLI (issue 4).

The paper's claims are checked on SHORTENED runs (a few simulated seconds); `mrrctl paper` runs the
full-length versions. Expected values of the metrics come from closed forms on synthetic series.
"""
import json
import math
from dataclasses import replace

import numpy as np
import pytest

from cli import figures
from cli.main import main
from shared.core.errors import InputError
from shared.runtime.motion import list_scenarios
from shared.sim.simulation import (FIGURE_KINDS, SimulationResult, highpass, load_scenario, metrics, run, run_scenario,
                                   scenario_from_dict)

pytestmark = pytest.mark.filterwarnings("ignore:.*triangle inequality")


def _short(name: str, duration: float, **plant_changes):
    scenario = load_scenario(name)
    if plant_changes:
        scenario = replace(scenario, plant=replace(scenario.plant, **plant_changes))
    return {(r.assembly, r.controller): r for r in run_scenario(scenario, duration_s=duration)}


@pytest.fixture(scope="module")
def disturbed():
    """paper-payload-disturbance shortened: the step at 3 s instead of 25 s, 6 s in all."""
    return _short("paper-payload-disturbance", 6.0, disturbance_start_s=3.0)


# ---------------------------------------------------------------------------------------------
# The paper's claims, in direction, on short runs
# ---------------------------------------------------------------------------------------------
def test_claim1_robust_beats_id_pid_on_all_six_assemblies():
    runs = _short("paper-assemblies", 4.0)
    for i in range(1, 7):
        robust, pid = metrics(runs[f"paper-{i}", "robust"]), metrics(runs[f"paper-{i}", "id_pid"])
        assert robust["rms_error_rad"] < pid["rms_error_rad"], f"paper-{i}"


def test_claim2_robust_below_id_pid_before_and_after_the_disturbance(disturbed):
    robust, pid = metrics(disturbed["paper-5", "robust"]), metrics(disturbed["paper-5", "id_pid"])
    assert robust["rms_error_before_disturbance_rad"] < pid["rms_error_before_disturbance_rad"]
    assert robust["rms_error_after_disturbance_rad"] < pid["rms_error_after_disturbance_rad"]
    # the step is felt: the error after it is larger than before, for both
    for m in (robust, pid):
        assert m["rms_error_after_disturbance_rad"] > 1.5 * m["rms_error_before_disturbance_rad"]


def test_claim2_robust_error_returns_to_its_pre_disturbance_level(disturbed):
    robust, pid = metrics(disturbed["paper-5", "robust"]), metrics(disturbed["paper-5", "id_pid"])
    assert robust["recovery_time_s"] is not None and robust["recovery_time_s"] <= 2.0
    assert pid["recovery_time_s"] is None or pid["recovery_time_s"] > robust["recovery_time_s"]


def test_claim3_kappa_rises_from_its_start_and_never_below_the_stability_bound(disturbed):
    r = disturbed["paper-5", "robust"]
    m = metrics(r)
    assert r.kappa_c[0] == pytest.approx(40.0)
    assert m["kappa_final"] > 40.0
    # eq. 31 direction: after a batch below the band kappa_C is larger, above it smaller
    lo, hi = r.psd_band
    updates = np.searchsorted(r.t, r.tuner_t)
    assert updates.size and np.all(r.psd_max[:3] < lo)  # it starts below the band
    for k, psd in zip(updates, r.psd_max):
        if psd < lo:
            assert r.kappa_c[k + 1] > r.kappa_c[k]
        elif psd > hi:
            assert r.kappa_c[k + 1] < r.kappa_c[k] or r.kappa_c[k + 1] <= 1 + r.rho_norm[k] + 1e-9
    # (kappa_eff >= 1 + ||w_ID|| of eq. 27 against drawn robots, not its own rho: tests/test_rho_reference.py)
    assert m["tuner_updates"] >= int(6.0 * 500 / 128) - 1
    assert lo == pytest.approx(2 * 2.4 ** 2 / 500) and hi == pytest.approx(2 * 2.8 ** 2 / 500)  # eq. 30


def test_claim3_tuner_rises_from_40_into_the_band():
    """Claim 3's direction in a shortened run: kappa_C rises from 40, max PSD_m moves from below the
    band into it (kappa_eff against eq. 27: tests/test_rho_reference.py). Whether it then stays in the
    band "most of the time" needs the full run: `mrrctl paper` reports it."""
    r = _short("paper-alternative", 20.0)["paper-5", "robust"]
    assert r.kappa_c[0] == 40.0 and r.kappa_c[-1] > 1.5 * 40.0
    lo, hi = r.psd_band
    centre = np.log(np.sqrt(lo * hi))
    first, last = r.psd_max[:10], r.psd_max[-10:]
    # the floor 1 + ||rho|| (rho with the measurement noise: up to ~57 here) beats kappa_init = 40 on some
    # cycles, and the tuner sees kappa_eff z: the first batches sit below the band, not every one of them
    assert np.median(first) < lo
    assert np.abs(np.log(last) - centre).mean() < 0.5 * np.abs(np.log(first) - centre).mean()
    assert np.mean((last >= lo) & (last <= hi)) >= 0.3


def test_claim4_classical_robust_commands_much_larger_high_frequency_torques():
    runs = _short("paper-alternative", 3.0)
    robust, classical = metrics(runs["paper-5", "robust"]), metrics(runs["paper-5", "classical"])
    assert classical["torque_highfreq_rms_nm"] > 2.0 * robust["torque_highfreq_rms_nm"]
    assert classical["torque_rms_nm"] > robust["torque_rms_nm"]


def test_claim5_panda_robust_beats_id_pid_also_on_joints_6_and_7():
    runs = _short("panda", 3.0)
    robust, pid = metrics(runs["panda", "robust"]), metrics(runs["panda", "id_pid"])
    assert robust["rms_error_rad"] < pid["rms_error_rad"]
    for j in (5, 6):
        assert robust["rms_error_per_joint_rad"][j] < pid["rms_error_per_joint_rad"][j]


# ---------------------------------------------------------------------------------------------
# The loop itself
# ---------------------------------------------------------------------------------------------
def test_a_run_is_deterministic_for_a_seed_and_never_emits_bad_torques():
    scenario = load_scenario("paper-payload-disturbance")
    assembly = scenario.assemblies[0]
    traj = scenario.trajectory_for(assembly)
    spec = replace(scenario.plant, disturbance_start_s=0.2)
    a = run(assembly, spec, scenario.control, traj, 0.5, "robust")
    b = run(assembly, spec, scenario.control, traj, 0.5, "robust")
    c = run(assembly, replace(spec, seed=1), scenario.control, traj, 0.5, "robust")
    np.testing.assert_array_equal(a.e, b.e)
    np.testing.assert_array_equal(a.tau, b.tau)
    assert not np.array_equal(a.e, c.e)
    assert a.t.size == 250 and a.t[1] == pytest.approx(1 / 500)
    np.testing.assert_allclose(a.e, a.q_d - a.q_true)
    np.testing.assert_array_equal(a.q_d[0], traj.sample(0.0).q)
    np.testing.assert_array_equal(a.q_true[0], traj.sample(0.0).q)  # starts at rest on the reference
    limit = np.array([75.504] * 4 + [40.0] * 2)
    assert np.all(np.isfinite(a.tau)) and np.all(np.abs(a.tau) <= limit + 1e-9)


def test_run_rejects_bad_arguments():
    scenario = load_scenario("panda")
    assembly, traj = scenario.assemblies[0], scenario.trajectory_for(scenario.assemblies[0])
    with pytest.raises(InputError, match="simulation.controller"):
        run(assembly, scenario.plant, scenario.control, traj, 1.0, "fuzzy")
    with pytest.raises(InputError, match="control.rate_hz"):
        run(assembly, scenario.plant, replace(scenario.control, rate_hz=500.0), traj, 1.0, "robust")
    with pytest.raises(InputError, match="simulation.duration_s"):
        run(assembly, scenario.plant, scenario.control, traj, -1.0, "robust")
    other = load_scenario("paper-alternative")
    with pytest.raises(InputError, match="trajectory"):
        run(assembly, scenario.plant, scenario.control, other.trajectory_for(other.assemblies[0]), 1.0, "robust")


# ---------------------------------------------------------------------------------------------
# Metrics against closed forms
# ---------------------------------------------------------------------------------------------
def _synthetic(e, tau, rate=500.0, disturbance_start=math.inf, tuner_t=(), psd=(), band=(1.0, 2.0),
               kappa=None, rho=None, cutoff=50.0):
    k, n = e.shape
    kappa = np.full(k, 10.0) if kappa is None else kappa
    rho = np.zeros(k) if rho is None else rho
    return SimulationResult(
        assembly="synthetic", controller="robust", joint_names=tuple(f"j{i}" for i in range(n)), rate_hz=rate,
        delay_cycles=0, t=np.arange(k) / rate, q_true=np.zeros((k, n)), q_d=e, e=e, tau=tau,
        tau_robust=np.zeros((k, n)), kappa_c=kappa, kappa_eff=np.maximum(kappa, 1 + rho), rho_norm=rho,
        saturated=np.zeros(k, bool), rate_limited=np.zeros(k, bool), tuner_t=np.asarray(tuner_t, float), psd_max=np.asarray(psd, float), psd_band=band, psd_cutoff_hz=cutoff,
        disturbance_start_s=disturbance_start, wall_s=1.0)


def test_error_and_torque_metrics_match_closed_forms():
    rate, seconds = 500.0, 4.0
    t = np.arange(int(rate * seconds)) / rate
    e = np.tile([0.03, -0.04], (t.size, 1))  # constant: ||e|| = 0.05
    e[100] = [0.3, 0.4]  # one sample of ||e|| = 0.5
    low, high = 3.0 * np.sin(2 * np.pi * 5 * t), 0.7 * np.sin(2 * np.pi * 150 * t)
    tau = np.stack([low + high, np.full(t.size, 2.0)], axis=1)
    m = metrics(_synthetic(e, tau, rate))
    k = t.size
    assert m["rms_error_rad"] == pytest.approx(math.sqrt(((k - 1) * 0.05 ** 2 + 0.5 ** 2) / k))
    assert m["max_error_rad"] == pytest.approx(0.5)
    # RMS of ||tau||: mean of 9/2 + 0.49/2 + 4
    assert m["torque_rms_nm"] == pytest.approx(math.sqrt(4.5 + 0.245 + 4.0), rel=1e-9)
    # above 50 Hz only the 150 Hz sine remains (whole number of periods: exact)
    assert m["torque_highfreq_rms_nm"] == pytest.approx(0.7 / math.sqrt(2), rel=1e-9)
    np.testing.assert_allclose(highpass(tau, rate, 50.0)[:, 0], high, atol=1e-9)
    assert m["rms_error_after_disturbance_rad"] is None and m["recovery_time_s"] is None
    assert m["realtime_factor"] == pytest.approx(seconds)


def test_disturbance_metrics_and_recovery_time_match_closed_forms():
    rate = 500.0
    t = np.arange(int(rate * 12)) / rate
    norm = np.where((t >= 6.0) & (t < 8.0), 0.1, 0.01)  # a 2 s excursion after the step at 6 s
    e = np.stack([norm, np.zeros_like(norm)], axis=1)
    m = metrics(_synthetic(e, np.zeros_like(e), rate, disturbance_start=6.0))
    assert m["rms_error_before_disturbance_rad"] == pytest.approx(0.01)
    assert m["rms_error_after_disturbance_rad"] == pytest.approx(math.sqrt((2 * 0.01 + 4 * 1e-4) / 6))
    # from tau on, the mean square is ((2 - tau) 0.1^2 + 4 x 0.01^2) / (6 - tau) <= (1.5 x 0.01)^2
    # for tau >= (0.02 + 4e-4 - 6 x 2.25e-4) / (0.01 - 2.25e-4)
    tau = (0.02 + 4e-4 - 6 * 2.25e-4) / (0.01 - 2.25e-4)
    assert m["recovery_time_s"] == pytest.approx(tau, abs=1.5 / rate)
    never = np.where(t >= 6.0, 0.1, 0.01)
    e_never = np.stack([never, never], axis=1)
    assert metrics(_synthetic(e_never, np.zeros_like(e_never), rate, disturbance_start=6.0))["recovery_time_s"] is None


def test_psd_in_band_fraction_counts_updates_after_settling():
    e = np.zeros((500 * 20, 1))
    tuner_t = [1.0, 2.0, 6.0, 7.0, 8.0, 9.0]
    psd = [5.0, 5.0, 1.5, 0.5, 1.9, 3.0]  # band [1, 2]: after 5 s two of four inside
    m = metrics(_synthetic(e, e, tuner_t=tuner_t, psd=psd))
    assert m["psd_in_band_fraction"] == pytest.approx(0.5)
    kappa = np.linspace(10, 20, e.shape[0])
    rho = np.full(e.shape[0], 12.0)  # the floor 1 + rho = 13 binds while kappa < 13
    m = metrics(_synthetic(e, e, kappa=kappa, rho=rho))
    assert m["kappa_final"] == pytest.approx(20.0)
    assert m["kappa_eff_min_margin"] == pytest.approx(0.0)
    assert m["kappa_floor_active_fraction"] == pytest.approx(0.3, abs=1e-3)


def test_xi_bound_and_psd_after_entry_metrics_count_from_the_first_cycle_inside():
    e = np.zeros((1000, 1))
    xi = np.concatenate([np.full(100, 5.0), np.full(900, 0.5)])  # a transient above the bound 1
    xi[500] = 2.0  # one excursion after it
    r = replace(_synthetic(e, e, tuner_t=[1.0, 2.0, 3.0, 4.0, 6.0], psd=[5.0, 1.5, 0.5, 1.9, 1.2]),
                xi_norm=xi, xi_bound=np.ones(1000), rho10_norm=np.full(1000, 12.0))
    m = metrics(r)
    assert m["xi_outside_bound_fraction"] == pytest.approx(101 / 1000)
    assert m["xi_outside_after_transient_fraction"] == pytest.approx(1 / 900)
    assert m["xi_norm_max"] == 5.0 and m["xi_bound_max"] == 1.0 and m["xi_bound_over_norm_min"] == 0.2
    assert m["psd_in_band_after_entry_fraction"] == pytest.approx(3 / 4)  # from the 2nd update on
    assert m["kappa_floor_x10_fraction"] == 1.0  # kappa_C 10 below 1 + 12 throughout


def test_payload_run_voids_the_bound_on_every_cycle(disturbed):
    """The payload puts the true robot outside the box, the step beyond disturbance_bound 0: no premise holds."""
    m = metrics(disturbed[("paper-5", "robust")])
    assert m["xi_bound_void_fraction"] == 1.0 and m["xi_bound_max"] is None
    assert m["kappa_floor_x10_fraction"] is not None


@pytest.mark.parametrize("scenario", ["paper-alternative", "panda"])
def test_ultimate_bound_is_never_below_the_true_xi_where_its_premise_holds(scenario, capsys):
    """`mrrctl sim` at both command delays: on every cycle where the bound is not void (the command not cut, the
    noise in its band, no payload, no disturbance beyond its bound) the true ||xi|| is within it."""
    for delay in ("0", "1"):
        assert main(["sim", scenario, "--duration", "2", "--delay-cycles", delay, "--json"]) == 0
        robust = next(r for r in json.loads(capsys.readouterr().out)["runs"] if r["controller"] == "robust")
        assert robust["xi_bound_void_fraction"] < 1.0
        assert robust["xi_outside_bound_fraction"] == 0.0 and robust["xi_bound_over_norm_min"] > 1.0


# ---------------------------------------------------------------------------------------------
# Scenario files
# ---------------------------------------------------------------------------------------------
def test_shipped_scenarios_load_with_the_papers_settings():
    assert set(list_scenarios()) >= {"paper-assemblies", "paper-payload-disturbance", "paper-alternative", "panda"}
    fig6 = load_scenario("paper-assemblies")
    assert [a.name for a in fig6.assemblies] == [f"paper-{i}" for i in range(1, 7)]
    assert fig6.control.kappa_init == 40 and fig6.control.tuner_window == 128 and fig6.control.eta == 1.1
    assert (fig6.control.sigma_u_min, fig6.control.sigma_u_max, fig6.control.tuner_lambda) == (2.4, 2.8, 0.02)
    assert fig6.plant.rate_hz == 500 and fig6.plant.model_error.mass == 0.04 and fig6.plant.payload_kg == 0
    dist = load_scenario("paper-payload-disturbance")
    assert dist.plant.payload_kg == 2.0 and dist.plant.disturbance_start_s == 25.0
    assert dist.plant.disturbance_nm == (14, 14, 10, 10, 8, 8) and dist.duration_s >= 40
    assert load_scenario("paper-alternative").controllers == ("robust", "classical")
    panda = load_scenario("panda")
    assert panda.plant.rate_hz == panda.control.rate_hz == 1000
    assert panda.plant.model_error.mode == "uniform" and panda.control.tuner_lambda == 0.0025
    assert (panda.control.sigma_u_min, panda.control.sigma_u_max) == (0.7, 0.8)
    assert set(FIGURE_KINDS) == set(figures.FIGURES) == set(figures.TITLES)


def _scenario_dict(**changes):
    base = json.loads(json.dumps({
        "name": "x", "assemblies": ["paper-5"], "controllers": ["robust", "id_pid"], "duration_s": 5,
        "plant": {"rate_hz": 500}, "control": {"kappa_init": 40},
        "trajectory": {"kind": "sin_squared_within", "omega": [0.3] * 6, "scale": 0.3}, "figures": ["tuning"]}))
    for key, value in changes.items():
        if "." in key:
            outer, inner = key.split(".")
            base[outer][inner] = value
        elif value is None:
            base.pop(key)
        else:
            base[key] = value
    return base


@pytest.mark.parametrize("changes, where", [
    ({"speed": 2}, "scenario"),
    ({"duration_s": None}, "scenario.duration_s"),
    ({"duration_s": 0}, "scenario.duration_s"),
    ({"controllers": ["robust", "mpc"]}, "scenario.controllers"),
    ({"assemblies": ["paper-99"]}, "scenario.assemblies[0] ('paper-99'): assembly"),
    ({"plant.rate_hz": -5}, "scenario.plant.rate_hz"),
    ({"plant.disturbance_nm": [1, 2, 3]}, "scenario.plant.disturbance_nm"),
    ({"control.rate_hz": 1000}, "scenario.control.rate_hz"),
    ({"control.tuner_lambda": -1}, "scenario.control.tuner_lambda"),
    ({"trajectory": {"kind": "sin_squared", "C": [3.5] * 6, "omega": [0.1] * 6}},
     "scenario.trajectory joint 1 ('21_joint_1')"),
    ({"figures": ["fig13"]}, "scenario.figures"),
    ({"figures": ["tuning"], "controllers": ["id_pid"]}, "scenario.figures"),
])
def test_bad_scenario_fields_raise_input_error_naming_them(changes, where):
    with pytest.raises(InputError) as err:
        scenario_from_dict(_scenario_dict(**changes))
    assert err.value.where == where


def test_unknown_scenario_name_lists_the_shipped_ones():
    with pytest.raises(InputError, match="paper-assemblies"):
        load_scenario("paper-13")


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------
def test_cli_sim_json_and_figures(tmp_path, capsys):
    assert main(["sim", "paper-payload-disturbance", "--duration", "1.5", "--seed", "3", "--json",
                 "--out", str(tmp_path)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["scenario"] == "paper-payload-disturbance" and out["duration_s"] == 1.5 and out["seed"] == 3
    assert [(r["assembly"], r["controller"]) for r in out["runs"]] == [("paper-5", "robust"), ("paper-5", "id_pid")]
    for r in out["runs"]:
        for key in ("rms_error_rad", "max_error_rad", "torque_rms_nm", "torque_highfreq_rms_nm", "realtime_factor"):
            assert isinstance(r[key], float) and r[key] > 0
        assert r["rms_error_after_disturbance_rad"] is None  # the step at 25 s is after 1.5 s
    assert out["runs"][0]["kappa_final"] > 0 and out["runs"][1]["kappa_final"] is None
    assert out["runs"][1]["psd_in_band_fraction"] is None
    robust, id_pid = out["runs"]  # the ultimate bound against the run: the robust one only
    # the 2 kg payload is outside the parameter box from the start: the bound's premise never holds
    assert robust["xi_bound_void_fraction"] == 1.0 and robust["xi_outside_bound_fraction"] is None
    assert id_pid["xi_outside_bound_fraction"] is None
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert pngs == ["paper-payload-disturbance-error_norm.png", "paper-payload-disturbance-joint_errors.png",
                    "paper-payload-disturbance-tuning.png"]
    assert all((tmp_path / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)


def test_cli_sim_table_and_bad_input(capsys):
    assert main(["sim", "paper-alternative", "--duration", "0.5"]) == 0
    text = capsys.readouterr().out
    assert "classical" in text and "robust" in text and "ξ out of bound" in text
    assert main(["sim", "nope"]) == 2
    assert "scenario" in capsys.readouterr().err
    assert main(["sim", "panda", "--duration", "-1"]) == 2
    assert "--duration" in capsys.readouterr().err


def test_cli_paper_writes_a_report_with_every_claim(tmp_path, capsys):
    assert main(["paper", "--out", str(tmp_path), "--duration", "1", "--mc-runs", "3", "--mc-samples", "50"]) == 0
    report = (tmp_path / "report.md").read_text()
    assert "## Claims" in report
    assert "3 Monte Carlo runs of 50 random configurations" in report
    assert "## The ultimate bound on ‖ξ‖ (docs/guarantee.md)" in report and "| paper-payload-disturbance | paper-5 |" in report
    for name in ("paper-payload-disturbance", "panda"):  # both PSD estimators side by side
        assert f"| {name} | paper |" in report and f"| {name} | welch |" in report
    for number in range(1, 7):
        assert f"\n| {number} | " in report
    assert "| delay 0 | delay 1 |" in report
    for name in ("paper-assemblies", "paper-payload-disturbance", "paper-alternative", "panda"):
        assert f"### {name}, delay 0" in report and f"### {name}, delay 1" in report
    assert "rate-limited" in report
    links = [line[line.index("(") + 1:-1] for line in report.splitlines() if line.startswith("![")]
    assert len(links) == 9 and all((tmp_path / link).is_file() for link in links)
    printed = capsys.readouterr().out
    assert printed.count("claim ") == 12 and printed.count("(delay 1)") == 6


def test_paper_claims_are_computed_from_the_metrics():
    from cli.paper import evaluate_claims

    def rec(assembly, controller, **m):
        base = {"rms_error_rad": 0.02, "rms_error_per_joint_rad": [0.01] * 7, "torque_rms_nm": 10.0,
                "torque_highfreq_rms_nm": 1.0, "rms_error_before_disturbance_rad": 0.02,
                "rms_error_after_disturbance_rad": 0.02, "recovery_time_s": 1.0, "kappa_max": 80.0,
                "kappa_final": 70.0, "psd_in_band_fraction": 0.8, "kappa_eff_min_margin": 0.5,
                "kappa_floor_active_fraction": 0.0, "rate_limited_fraction": 0.0, "psd_above_band_updates": 4,
                "kappa_down_when_psd_above_fraction": 0.75}
        return {"assembly": assembly, "controller": controller, **base, **m}

    good = {
        "paper-assemblies": [r for i in range(1, 7) for r in (rec(f"paper-{i}", "robust", rms_error_rad=0.01),
                                                            rec(f"paper-{i}", "id_pid"))],
        "paper-payload-disturbance": [rec("paper-5", "robust", rms_error_before_disturbance_rad=0.01,
                                          rms_error_after_disturbance_rad=0.012),
                                      rec("paper-5", "id_pid", recovery_time_s=None)],
        "paper-alternative": [rec("paper-5", "robust"), rec("paper-5", "classical", torque_highfreq_rms_nm=3.0)],
        "panda": [rec("panda", "robust", rms_error_rad=0.01, rms_error_per_joint_rad=[0.01] * 5 + [0.005] * 2),
                  rec("panda", "id_pid")],
    }
    kappa = {"paper-payload-disturbance": 40.0}
    assert [c.holds for c in evaluate_claims(good, kappa)] == [True] * 6
    bad = json.loads(json.dumps(good))
    bad["paper-assemblies"][6]["rms_error_rad"] = 0.03  # paper-4 robust worse
    bad["paper-payload-disturbance"][0]["recovery_time_s"] = 7.0
    bad["paper-payload-disturbance"][0]["psd_in_band_fraction"] = 0.3
    bad["paper-alternative"][1]["torque_highfreq_rms_nm"] = 1.5
    bad["panda"][0]["rms_error_per_joint_rad"][6] = 0.009
    bad["panda"][0]["kappa_down_when_psd_above_fraction"] = 0.5  # not more than half
    claims = evaluate_claims(bad, kappa)
    assert [c.holds for c in claims] == [False] * 6
    # claim 3 on kappa_C itself: below 1 + ||rho|| in more than 1 % of the cycles fails it
    floor = json.loads(json.dumps(good))
    floor["paper-payload-disturbance"][0]["kappa_floor_active_fraction"] = 0.02
    assert [c.holds for c in evaluate_claims(floor, kappa)][2] is False
    never = json.loads(json.dumps(good))
    never["panda"][0]["psd_above_band_updates"], never["panda"][0]["kappa_down_when_psd_above_fraction"] = 0, None
    assert evaluate_claims(never, kappa)[5].holds is False  # the power never rose above the band: not shown
    assert "paper-4" in claims[0].evidence and "NOT below" in claims[0].evidence
    missing = evaluate_claims({k: v for k, v in good.items() if k != "panda"}, kappa)
    assert missing[4].holds is None and missing[5].holds is None and [c.holds for c in missing[:4]] == [True] * 4
