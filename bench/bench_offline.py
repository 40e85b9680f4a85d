#!/usr/bin/env python3
"""Offline speed benchmark: ehs_ros's compiled closed loop against the same loop written the
way a Python user otherwise would.

    PYTHONPATH=. .venv/bin/python bench/bench_offline.py [--law optimal_reaching] [--runs 5]
                                                          [--profile] [--json out.json]

1. ``ehs_ros.simulator.simulate`` on scenario 1 (y_d = 0.05 sin(0.2 pi t)), tau = 1e-5 s,
   20 s = 2,000,000 control steps, one RK4 substep per step (max substep 1e-5 s), every
   sample recorded, after JIT warm-up. Median (and min) of ``--runs`` wall times and of the
   process CPU time (time.process_time: what the run itself used, less sensitive than wall
   time to the other jobs on a shared machine), in s and ns per control step. Target
   (issue 10): <= 0.12 s.
2. Baselines over a short horizon (the same scenario, law, tau and initial state):
   (a) scipy.integrate.solve_ivp between samples: adaptive RK45 (rtol 1e-10) and RK45 with
       max_step = tau; (b) python-control ``nlsys`` + ``input_output_response`` per sample.
   Each re-states the plant equations (eqs 1-7), the reference and the law in plain
   Python/numpy: THAT CODE IS A BENCHMARK BASELINE ONLY (the project's single implementation
   is ehs_ros.model / ehs_ros.laws / ehs_ros.control). Printed: per-step cost, ratio to ours,
   and max |y_baseline - y_ours| over the horizon (apples to apples).
3. ``--profile``: where a step's time goes (plant RK4, plant measurement, reference +
   derivative source, law, recording), from small compiled loops around the core kernels,
   each the minimum of 5 runs' process CPU time. The control step is the product's: the
   kernel ``Controller.step_arguments()`` binds (ehs_ros.law_loop.law_step, from numba's disk
   cache), as the controller node and the offline loop use it.

The machine is shared and noisy: read medians and ratios, together with the load average
printed with them. Nothing here is a test.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from ehs_ros.config import load_mapping  # noqa: E402
from ehs_ros.control import ControllerSettings, Reference  # noqa: E402
from ehs_ros.laws import get_law  # noqa: E402
from ehs_ros.model import PlantParameters  # noqa: E402
from ehs_ros.simulator import SimulationSettings, simulate, simulate_metrics, warm_up  # noqa: E402
from ehs_ros.validation import check_period  # noqa: E402


TARGET_S = 0.12          # issue 10: the 2,000,000-step run, every sample recorded


# ============================================================================ machine
def machine_info() -> dict:
    info = {"python": platform.python_version(), "platform": platform.platform(),
            "nproc": os.cpu_count(), "affinity": len(os.sched_getaffinity(0)),
            "load_average_1_5_15": [round(v, 2) for v in os.getloadavg()]}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu"] = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import numba
    import scipy
    info["numpy"], info["numba"], info["scipy"] = np.__version__, numba.__version__, scipy.__version__
    try:
        import control
        info["control"] = control.__version__
    except ImportError:
        info["control"] = None
    return info


def scenario_settings(law: str, tau_s: float, duration_s: float, integrator: str = "rk4") -> SimulationSettings:
    s1 = load_mapping("scenarios.yaml")["scenario_1"]
    reference = Reference(s1["amplitude_m"], s1["frequency_rad_per_s"], s1["offset_m"])
    controller = ControllerSettings(law=law, period=check_period(tau_s), reference=reference,
                                    activation_delay_s=s1["activation_delay_s"])
    return SimulationSettings(controller, plant=PlantParameters.from_yaml("plant_table1.yaml"),
                              duration_s=duration_s, max_substep_s=1e-5, integrator=integrator)


# ============================================================================ ours
def time_ours(settings: SimulationSettings, runs: int) -> dict:
    walls, cpus, main_cpus = [], [], []
    result = None
    for _ in range(runs):
        # The previous run's record is released here, not inside the timed call (unmapping
        # 144 MB costs the main thread ~20 ms of CPU; it is not part of a run).
        result = None
        c0 = time.process_time()
        m0 = time.thread_time()
        result = simulate(settings)
        main_cpus.append(time.thread_time() - m0)
        cpus.append(time.process_time() - c0)
        walls.append(result.wall_time_s)
    n = settings.n_steps
    return {"steps": n, "substeps_per_step": settings.n_substeps, "runs": runs,
            "wall_median_s": statistics.median(walls), "wall_min_s": min(walls),
            "cpu_median_s": statistics.median(cpus), "cpu_min_s": min(cpus),
            "ns_per_step_median": statistics.median(walls) / n * 1e9,
            "ns_per_step_min": min(walls) / n * 1e9,
            "walls_s": walls, "cpus_s": cpus, "wall_first_s": walls[0], "cpu_first_s": cpus[0],
            "main_thread_cpus_s": main_cpus, "main_thread_cpu_min_s": min(main_cpus),
            "main_thread_cpu_median_s": statistics.median(main_cpus),
            "mean_abs_error_m": float(np.mean(np.abs(result.e)))}


# ============================================================================ baselines
# ---- BENCHMARK BASELINE ONLY: plain-Python re-statement of eqs 1-7, the reference, the
# ---- ideal derivative source and the OR/Levant/QC laws, as a user without ehs_ros would
# ---- write them. Not used anywhere else; the project's implementation is ehs_ros.*.
class PythonLoop:
    def __init__(self, settings: SimulationSettings):
        p = settings.plant
        self.p = p
        c = settings.controller
        self.ref = c.reference
        self.law = c.law
        self.gains = dict(c.gains)
        self.u_max = c.output_limit()
        self.tau = c.period.sample_s

    # plant (eq 1-7), pressures clamped inside the square roots as in the model docstring
    def rhs(self, t: float, x, u: float):
        p = self.p
        y, v, p1, p2 = float(x[0]), float(x[1]), float(x[2]), float(x[3])
        p1 = min(max(p1, p.Pr_Pa), p.Ps_Pa)
        p2 = min(max(p2, p.Pr_Pa), p.Ps_Pa)
        kt_u = p.kt_m3_per_s_V_sqrtPa * u
        if u > 0:
            q1, q2 = kt_u * math.sqrt(p.Ps_Pa - p1), kt_u * math.sqrt(p2 - p.Pr_Pa)
        elif u < 0:
            q1, q2 = kt_u * math.sqrt(p1 - p.Pr_Pa), kt_u * math.sqrt(p.Ps_Pa - p2)
        else:
            q1 = q2 = 0.0
        leak = p.Ct_m3_per_s_Pa * (p1 - p2)
        d1 = p.d1_amplitude_m_per_s2 * math.sin(p.d1_frequency_rad_per_s * t)
        accel = (p.A1_m2 * p1 - p.A2_m2 * p2 - p.b_Ns_per_m * v - p.load_force_N) / p.m_kg + d1
        dp1 = p.beta_e_Pa / (p.V01_m3 + p.A1_m2 * y) * (q1 - p.A1_m2 * v - leak)
        dp2 = p.beta_e_Pa / (p.V02_m3 - p.A2_m2 * y) * (-q2 + p.A2_m2 * v + leak)
        return [v, accel, dp1, dp2]

    def limits(self, x):
        p = self.p
        x[2] = min(max(x[2], p.Pr_Pa), p.Ps_Pa)
        x[3] = min(max(x[3], p.Pr_Pa), p.Ps_Pa)
        if x[0] <= p.stroke_min_m:
            x[0], x[1] = p.stroke_min_m, max(x[1], 0.0)
        elif x[0] >= p.stroke_max_m:
            x[0], x[1] = p.stroke_max_m, min(x[1], 0.0)

    def control(self, t: float, x) -> float:
        a, w, off = self.ref.amplitude_m, self.ref.frequency_rad_per_s, self.ref.offset_m
        accel = self.rhs(t, x, 0.0)[1]          # ideal source: true acceleration incl. d1
        e = float(x[0]) - (a * math.sin(w * t) + off)
        e_dot = float(x[1]) - a * w * math.cos(w * t)
        e_ddot = accel + a * w * w * math.sin(w * t)
        u = getattr(self, "_" + self.law)(e, e_dot, e_ddot)
        return min(max(u, -self.u_max), self.u_max)

    @staticmethod
    def _sgn(x: float) -> float:
        return 1.0 if x > 0 else (-1.0 if x < 0 else 0.0)

    def _optimal_reaching(self, e, ed, edd):
        g = self.gains
        alpha = g["alpha"]
        ar = alpha * g["Km"] - g["C"]
        if e == 0 and ed == 0 and edd == 0:
            return 0.0
        u1 = self._sgn(edd)
        a2 = edd * abs(edd) / (2 * ar)
        u2 = self._sgn(ed + a2)
        rad = max(u2 * ed + edd * edd / (2 * ar), 0.0)
        s = e + edd ** 3 / (3 * ar * ar) + u2 * (rad ** 1.5 / math.sqrt(ar) + ed * edd / ar)
        if e - edd ** 3 / (6 * ar * ar) == 0 and ed + a2 == 0:
            return -alpha * u1
        if s == 0:
            return -alpha * u2
        return -alpha * self._sgn(s)

    def _levant(self, e, ed, edd):
        g = self.gains
        j = g["jerk_scale"]
        inner = ed + g["beta1"] * j ** (1 / 3) * abs(e) ** (2 / 3) * self._sgn(e)
        scale = (j ** 3 * abs(ed) ** 3 + j ** 4 * e * e) ** (1 / 6)
        return -g["alpha"] * self._sgn(edd + g["beta2"] * scale * self._sgn(inner))

    def _quasi_continuous(self, e, ed, edd):
        g = self.gains
        b1 = g["beta1"] * g["jerk_scale"] ** (1 / 3)
        b2 = g["beta2"] * math.sqrt(g["jerk_scale"])
        n1 = abs(ed) + b1 * abs(e) ** (2 / 3)
        phi1 = ed + b1 * abs(e) ** (2 / 3) * self._sgn(e)
        phi2 = edd + (b2 * phi1 / math.sqrt(n1) if n1 > 0 else 0.0)
        n2 = abs(edd) + b2 * math.sqrt(n1)
        return 0.0 if n2 == 0 else -g["alpha"] * phi2 / n2


def baseline_scipy(settings: SimulationSettings, n_steps: int, method_kwargs: dict) -> dict:
    from scipy.integrate import solve_ivp
    loop = PythonLoop(settings)
    x = settings.plant.initial_state().tolist()
    ys, us = np.empty(n_steps), np.empty(n_steps)
    tau = loop.tau
    start = time.perf_counter()
    for k in range(n_steps):
        t0, t1 = k * tau, (k + 1) * tau
        ys[k] = x[0]
        u = us[k] = loop.control(t0, x)
        sol = solve_ivp(loop.rhs, (t0, t1), x, args=(u,), **method_kwargs)
        x = sol.y[:, -1].tolist()
        loop.limits(x)
    wall = time.perf_counter() - start
    return {"steps": n_steps, "wall_s": wall, "ns_per_step": wall / n_steps * 1e9, "y": ys, "u": us}


def baseline_python_control(settings: SimulationSettings, n_steps: int) -> dict:
    import control as ct
    loop = PythonLoop(settings)
    plant = ct.nlsys(lambda t, x, u, params: loop.rhs(t, x, float(u[0])), None,
                     inputs=1, states=4, outputs=4, name="cylinder")
    x = settings.plant.initial_state()
    ys, us = np.empty(n_steps), np.empty(n_steps)
    tau = loop.tau
    start = time.perf_counter()
    for k in range(n_steps):
        t0, t1 = k * tau, (k + 1) * tau
        ys[k] = x[0]
        u = us[k] = loop.control(t0, x)
        response = ct.input_output_response(plant, [t0, t1], [u, u], x,
                                            solve_ivp_kwargs={"rtol": 1e-10, "atol": 1e-12})
        x = np.array(response.states[:, -1])
        loop.limits(x)
    wall = time.perf_counter() - start
    return {"steps": n_steps, "wall_s": wall, "ns_per_step": wall / n_steps * 1e9, "y": ys, "u": us}


# ============================================================================ profile
def profile(settings: SimulationSettings, n: int = 2_000_000) -> dict:
    """ns per control step of each part, by compiled loops around the core kernels."""
    import numba as nb
    from ehs_ros.control import Controller
    from ehs_ros.model import INTEGRATORS, new_cache, plant_advance, plant_measure

    @nb.njit
    def plant_only(x, p, cache, n, tau_ns, u_amp, integrator):
        for k in range(n):
            plant_advance(float(k * tau_ns) * 1e-9, float((k + 1) * tau_ns) * 1e-9, x,
                          u_amp * (1.0 if (k // 7) % 2 == 0 else -1.0), 1, p, cache, integrator)
        return x[0]

    @nb.njit
    def plant_and_measure(x, p, cache, meas, n, tau_ns, u_amp, integrator):
        s = 0.0
        for k in range(n):
            t = float(k * tau_ns) * 1e-9
            plant_measure(t, x, p, meas, cache)
            s += meas[4]
            plant_advance(t, float((k + 1) * tau_ns) * 1e-9, x,
                          u_amp * (1.0 if (k // 7) % 2 == 0 else -1.0), 1, p, cache, integrator)
        return s

    # The controller's step as the product calls it: Controller.step_arguments(), the step
    # kernel from ehs_ros.law_loop.law_step (numba's disk cache, not compiled here), in a
    # compiled loop so that the number is the step's own cost, not the interpreter's.
    @nb.njit
    def controller_only(step, law_p, memory, ref, p, ctrl, red, tau, diag, meas, n, tau_ns):
        s = 0.0
        for k in range(n):
            t = float(k * tau_ns) * 1e-9
            meas[0] = 1e-9 * ((k % 13) - 6)
            s += step(law_p, memory, t, meas, ref, p, ctrl, red, tau, diag)
        return s

    @nb.njit
    def law_only(law, law_p, memory, n, tau):
        s = 0.0
        for k in range(n):
            s += law(1e-9 * ((k % 13) - 6), 1e-6 * ((k % 7) - 3), 0.1 * ((k % 5) - 2), law_p, memory, tau)
        return s

    c = settings.controller
    plant = settings.plant
    p = plant.packed()
    spec = get_law(c.law)
    tau_ns = c.tau_ns
    meas = np.array([0.0, 0.0, *plant.initial_pressures(), 0.0])
    out = {}

    # Minimum of 5 of the process CPU time (time.process_time: what the part itself used, not
    # the time other jobs took the core): on a shared machine the least-disturbed run is the
    # best estimate of a part's own cost (the whole-loop numbers above are medians).
    def run(name, fn, make_args):
        fn(*make_args(1000))
        times = []
        for _ in range(5):
            args = make_args(n)
            t0 = time.process_time()
            fn(*args)
            times.append(time.process_time() - t0)
        out[name] = min(times) / n * 1e9

    def cpu_of(fn, *args, **kwargs) -> float:
        t0 = time.process_time()
        kept = fn(*args, **kwargs)          # released after the timing (unmapping is not part of a run)
        cpu = time.process_time() - t0
        del kept
        return cpu

    integrator = INTEGRATORS[settings.integrator]
    method = settings.integrator.upper()
    run(f"plant {method} step (plant_advance, 1 substep)", plant_only,
        lambda m: (plant.initial_state(), p, new_cache(), m, tau_ns, 20.0, integrator))
    run(f"plant {method} + plant_measure", plant_and_measure,
        lambda m: (plant.initial_state(), p, new_cache(), meas.copy(), m, tau_ns, 20.0, integrator))
    run("control_step (reference, ideal source, law, clamp)", controller_only,
        lambda m: (*Controller(c, plant).step_arguments(), meas.copy(), m, tau_ns))
    run("law kernel alone", law_only, lambda m: (spec.kernel, c.packed_law(), np.zeros(4), m, c.period.sample_s))
    for decimate in (1, 1000):
        s = SimulationSettings(c, plant=plant, duration_s=n * c.period.sample_s, decimate=decimate,
                               integrator=settings.integrator)
        simulate(s)
        times = [cpu_of(simulate, s) for _ in range(5)]
        out[f"whole loop, decimate={decimate}"] = min(times) / n * 1e9
    out["recording (decimate 1 minus 1000)"] = out["whole loop, decimate=1"] - out["whole loop, decimate=1000"]
    from ehs_ros.simulator import COLUMNS, record_array
    out["  of which record_array (fresh pages) alone"] = min(cpu_of(record_array, n, len(COLUMNS))
                                                           for _ in range(5)) / n * 1e9
    s = SimulationSettings(c, plant=plant, duration_s=n * c.period.sample_s, integrator=settings.integrator)
    simulate_metrics(s, window_start_s=0.05)
    times = [cpu_of(simulate_metrics, s, window_start_s=0.05) for _ in range(5)]
    out["whole loop, metrics in the loop (campaign), no record"] = min(times) / n * 1e9
    return out


# ============================================================================ main
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--law", default="optimal_reaching")
    parser.add_argument("--runs", type=int, default=5, help="timed runs of simulate() (>= 5)")
    parser.add_argument("--duration", type=float, default=20.0, help="horizon of our runs [s]")
    parser.add_argument("--tau", type=float, default=1e-5, help="control period [s]")
    parser.add_argument("--integrator", default="rk4", choices=("rk4", "rk3", "rk2"),
                        help="the plant's integrator (SimulationSettings.integrator; rk4 is the default)")
    parser.add_argument("--scipy-horizon", type=float, default=0.02, help="solve_ivp baselines' horizon [s]")
    parser.add_argument("--control-horizon", type=float, default=0.01, help="python-control baseline's horizon [s]")
    parser.add_argument("--skip-baselines", action="store_true")
    parser.add_argument("--profile", action="store_true", help="also print the per-step breakdown")
    parser.add_argument("--json", type=Path, help="write all numbers to this file")
    args = parser.parse_args(argv)
    if args.runs < 5:
        parser.error(f"--runs={args.runs}: at least 5 runs, the median is reported")

    report: dict = {"machine_before": machine_info()}
    m = report["machine_before"]
    print(f"machine: {m.get('cpu', '?')}, nproc={m['nproc']} (affinity {m['affinity']}), "
          f"load average {m['load_average_1_5_15']}; python {m['python']}, numpy {m['numpy']}, "
          f"numba {m['numba']}, scipy {m['scipy']}, control {m['control']}")

    settings = scenario_settings(args.law, args.tau, args.duration, args.integrator)
    t0 = time.perf_counter()
    warm_up([args.law])
    simulate(SimulationSettings(settings.controller, plant=settings.plant, duration_s=0.01))
    report["warm_up_s"] = time.perf_counter() - t0
    print(f"JIT warm-up (the loops for {args.law!r} and the kernels they call: from numba's disk "
          f"cache, compiled where it misses): {report['warm_up_s']:.2f} s")

    ours = time_ours(settings, args.runs)
    report["ours"] = ours
    verdict = (f"{'meets' if ours['cpu_median_s'] <= TARGET_S else 'MISSES'} the {TARGET_S:g} s target "
               f"in CPU time, {'meets' if ours['wall_median_s'] <= TARGET_S else 'MISSES'} it in wall time")
    print(f"\nours: simulate(), scenario 1, law {args.law}, tau {args.tau:g} s, {ours['steps']:,} steps x "
          f"{ours['substeps_per_step']} {args.integrator.upper()} substep, {args.duration:g} s, every sample recorded")
    print(f"  wall median {ours['wall_median_s']:.3f} s (min {ours['wall_min_s']:.3f}, cpu median "
          f"{ours['cpu_median_s']:.3f}) over {args.runs} runs = {ours['ns_per_step_median']:.0f} ns/step "
          f"(min {ours['ns_per_step_min']:.0f}); cpu min {ours['cpu_min_s']:.3f} s; {verdict}")
    print(f"  runs [s]: {', '.join(f'{w:.3f}' for w in ours['walls_s'])}; mean |e| = {ours['mean_abs_error_m']:.3g} m")
    print(f"  CPU of each run [s]: {', '.join(f'{c:.3f}' for c in ours['cpus_s'])} (the first is the first "
          f"touch of fresh record memory, what a user running once sees)")
    print(f"  of which the main thread (the loop; the record's pages are faulted in on a second thread) [s]: "
          f"{', '.join(f'{c:.3f}' for c in ours['main_thread_cpus_s'])}: the run's wall time on a machine with "
          f"a free core, whatever the load now")

    if not args.skip_baselines:
        report["baselines"] = {}
        print("\nbaselines (plain-Python plant + law; BASELINE code in this file only), same loop and tau:")
        cases = [
            ("scipy solve_ivp RK45 adaptive (rtol 1e-10) per sample", args.scipy_horizon,
             lambda s, n: baseline_scipy(s, n, {"method": "RK45", "rtol": 1e-10, "atol": 1e-12})),
            ("scipy solve_ivp RK45, max_step = tau, per sample", args.scipy_horizon,
             lambda s, n: baseline_scipy(s, n, {"method": "RK45", "max_step": args.tau, "rtol": 1e-6, "atol": 1e-9})),
            ("python-control nlsys + input_output_response per sample", args.control_horizon,
             baseline_python_control),
        ]
        for name, horizon, fn in cases:
            short = scenario_settings(args.law, args.tau, horizon)
            n = short.n_steps
            mine = simulate(short)
            try:
                res = fn(short, n)
            except ImportError as exc:
                print(f"  {name}: skipped ({exc})")
                continue
            diff = float(np.max(np.abs(res["y"] - mine.y)))
            same_u = int(np.sum(res["u"] == mine.u))
            du = float(np.max(np.abs(res["u"] - mine.u)))
            ratio = res["ns_per_step"] / ours["ns_per_step_median"]
            report["baselines"][name] = {"steps": n, "horizon_s": horizon, "wall_s": res["wall_s"],
                                         "ns_per_step": res["ns_per_step"], "ratio_to_ours": ratio,
                                         "max_abs_y_difference_m": diff, "max_abs_u_difference_V": du,
                                         "samples_with_equal_u": same_u}
            print(f"  {name}: {n} steps ({horizon:g} s) in {res['wall_s']:.2f} s = {res['ns_per_step'] / 1e3:.1f} "
                  f"us/step -> ours is {ratio:,.0f}x faster per step")
            print(f"    same trajectory: max |y - y_ours| = {diff:.2e} m (|y| <= {np.abs(mine.y).max():.2e} m), "
                  f"max |u - u_ours| = {du:.1e} V (bit-equal in {same_u}/{n} samples)")

    if args.profile:
        report["profile_ns_per_step"] = profile(settings)
        print("\nprofile (min of 5 CPU times, ns per control step, compiled loops around the core kernels):")
        for name, value in report["profile_ns_per_step"].items():
            print(f"  {name:55s} {value:8.1f}")

    report["machine_after"] = {"load_average_1_5_15": [round(v, 2) for v in os.getloadavg()]}
    print(f"\nload average after: {report['machine_after']['load_average_1_5_15']}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2, default=float) + "\n", encoding="utf-8")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
