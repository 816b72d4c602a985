"""The two FMUs of `hrftc-gen fmu` in closed loop under fmpy, as a co-simulation master runs
them, and the comparison with `simulate` on the same scenario.

The master (:func:`run_fmus`) does at each sample t_k what the simulation does: the arm's
state x(k) plus the scenario's measurement noise v(k) into the controller, one controller step
(τ(k) out), τ(k) and the losses ρ(k) into the arm with the scenario's process noise w(k) as its
``w`` input, one arm step (x(k+1) out). The noise is the scenario's seeded draws
(:func:`~hrftc_gen.run.sim.signal_chunks`), so the loop and `simulate` see the same numbers.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..emit.fmu import FMU_NAMES
from ..symbolic.model import N_JOINTS, N_STATES
from .scenario import Scenario, sensor_reading
from ..symbolic.control import LAWS
from .sim import signal_chunks


@dataclass
class CoSimulation:
    t: np.ndarray          # (N+1,)
    tau: np.ndarray        # (N+1, 3)
    alarm: np.ndarray      # (N+1, 3) booleans
    rho_hat: np.ndarray    # (N+1, 3)
    x: np.ndarray          # (N+1, 6): the arm's state at each sample
    status: np.ndarray     # (N+1,): the controller's status output


class _Slave:
    """One FMU instantiated for co-simulation, its variables by name."""

    def __init__(self, path: Path, name: str):
        try:
            from fmpy import extract, read_model_description
            from fmpy.fmi2 import FMU2Slave
        except ImportError:
            raise InputError("running the FMUs needs fmpy: pip install 'hrftc-gen[fmu]'") from None
        self.description = read_model_description(str(path))
        self.folder = extract(str(path))
        self.refs = {v.name: v.valueReference for v in self.description.modelVariables}
        self.slave = FMU2Slave(guid=self.description.guid, unzipDirectory=self.folder,
                               modelIdentifier=self.description.coSimulation.modelIdentifier,
                               instanceName=name)
        self.slave.instantiate()

    def refs_of(self, name: str, count: int) -> list[int]:
        return [self.refs[f"{name}[{i + 1}]"] for i in range(count)]

    def close(self) -> None:
        try:
            self.slave.terminate()
            self.slave.freeInstance()
        finally:
            shutil.rmtree(self.folder, ignore_errors=True)


def run_fmus(folder: str | Path, scenario: Scenario, Te: float, threshold: float,
             law: str = "hrftc") -> CoSimulation:
    """``scenario`` in closed loop with ``folder``'s hrftc_controller.fmu and hrftc_plant.fmu
    (module docstring): the controller's start from the scenario's filter start, ``threshold``
    and the scenario's warm-up, running ``law``."""
    folder = Path(folder)
    for name in FMU_NAMES:
        if not (folder / name).is_file():
            raise InputError(f"{folder}: no {name} (expected the output of `hrftc-gen fmu`)")
    controller = _Slave(folder / "hrftc_controller.fmu", "controller")
    try:
        plant = _Slave(folder / "hrftc_plant.fmu", "plant")
        try:
            return _loop(controller, plant, scenario, Te, threshold, law)
        finally:
            plant.close()
    finally:
        controller.close()


def _loop(controller: _Slave, plant: _Slave, scenario: Scenario, Te: float, threshold: float,
          law: str) -> CoSimulation:
    c, p = controller.slave, plant.slave
    start = scenario.filter
    for slave in (c, p):
        slave.setupExperiment(startTime=0.0)
        slave.enterInitializationMode()
    c.setReal(controller.refs_of("x_hat0", N_STATES), list(start.x0))
    c.setReal([controller.refs[n] for n in ("P0", "Q0", "R0", "threshold", "warmup")],
              [start.P0, start.Q0, start.R0, threshold, scenario.detector.warmup])
    c.setInteger([controller.refs["law"]], [LAWS.index(law)])
    p.setReal(plant.refs_of("x0", N_STATES), list(scenario.x0))
    for slave in (c, p):
        slave.exitInitializationMode()

    y_in = controller.refs_of("y", N_STATES)
    reference_in = [r for name in ("theta_ref", "omega_ref", "alpha_ref")
                    for r in controller.refs_of(name, N_JOINTS)]
    tau_out = controller.refs_of("tau", N_JOINTS)
    rho_hat_out = controller.refs_of("rho_hat", N_JOINTS)
    alarm_out = controller.refs_of("alarm", N_JOINTS)
    status_out = [controller.refs["status"]]
    plant_in = (plant.refs_of("tau", N_JOINTS) + plant.refs_of("rho", N_JOINTS)
                + plant.refs_of("w", N_STATES))
    state_out = plant.refs_of("theta", N_JOINTS) + plant.refs_of("omega", N_JOINTS)

    _, t, rho, _, _, w, v = next(signal_chunks(scenario, Te))
    references = np.hstack(scenario.reference.evaluate(t))
    n = len(t)
    run = CoSimulation(t, np.zeros((n, N_JOINTS)), np.zeros((n, N_JOINTS), bool),
                       np.zeros((n, N_JOINTS)), np.zeros((n, N_STATES)), np.zeros(n, int))
    x = np.asarray(p.getReal(state_out))
    y = np.full(N_STATES, np.nan)
    for k in range(n):
        y = sensor_reading(y, x, v[k])
        c.setReal(y_in + reference_in, [*y, *references[k]])
        c.doStep(currentCommunicationPoint=t[k], communicationStepSize=Te)
        run.tau[k] = tau = c.getReal(tau_out)
        run.rho_hat[k] = c.getReal(rho_hat_out)
        run.alarm[k] = c.getBoolean(alarm_out)
        run.status[k] = c.getInteger(status_out)[0]
        run.x[k] = x
        if k < len(w):  # the run's last sample: the arm is not moved on
            p.setReal(plant_in, [*tau, *rho[k], *w[k]])
            p.doStep(currentCommunicationPoint=t[k], communicationStepSize=Te)
            x = np.asarray(p.getReal(state_out))
    return run


#: hrftc_step's status for a step that re-initialised an unusable state (hrftc.h).
RECOVERED = 1

#: The largest torque difference the double-precision FMUs may show against `simulate`.
TORQUE_TOLERANCE = 1e-9


def compare_with_simulate(folder: str | Path, config, scenario: Scenario, threshold: float,
                          law: str = "hrftc") -> dict:
    """The FMUs' loop against `simulate` (C backend, AJUKF) on ``scenario``: fmpy's validation
    of each FMU, the largest torque and state differences, and the first alarm of each
    actuator in both; ``passed`` when both FMUs validate, the torques agree within
    :data:`TORQUE_TOLERANCE` and every alarm sample is the same.

    The FMU runs ``hrftc_step``, which re-initialises a state it finds unusable (status
    HRFTC_RECOVERED); `simulate` runs the controller's step, which has no such recovery, so
    from a first recovery on the two are different controllers: they are compared up to it
    (``compared_until``) and the check does not pass."""
    from fmpy.validation import validate_fmu

    from .backends import engine_for
    from .sim import simulate_closed_loop

    folder = Path(folder)
    problems = {name: validate_fmu(str(folder / name))
                for name in FMU_NAMES}
    run = run_fmus(folder, scenario, config.discretisation.Te, threshold, law)
    truth, _, log = simulate_closed_loop(engine_for("c", config), config, scenario, law,
                                         "ajukf", threshold)
    recovered = np.flatnonzero(run.status == RECOVERED)
    until = min(int(recovered[0]) if len(recovered) else len(run.t), len(truth.t))

    def first_alarms(alarm):
        return [float(run.t[np.argmax(alarm[:until, j])]) if alarm[:until, j].any() else None
                for j in range(N_JOINTS)]

    report = {"scenario": scenario.name, "validation": problems,
              "recoveries": int(len(recovered)),
              "first_recovery": float(run.t[recovered[0]]) if len(recovered) else None,
              "compared_until": float(run.t[until - 1]) if until else 0.0,
              "max_torque_difference": float(np.abs(truth.tau[:until] - run.tau[:until]).max()),
              "max_state_difference": float(np.abs(truth.x[:until] - run.x[:until]).max()),
              "alarms_identical": bool((log.alarm[:until] == run.alarm[:until]).all()),
              "first_alarm_fmu": first_alarms(run.alarm),
              "first_alarm_simulate": first_alarms(log.alarm)}
    report["failures"] = [reason for reason, failed in (
        ("an FMU does not validate", any(problems.values())),
        ("hrftc_step recovered its state, which simulate's step cannot", len(recovered) > 0),
        ("simulate's run stopped early", len(truth.t) != len(run.t)),
        ("the alarms differ", not report["alarms_identical"]),
        ("the torques differ beyond the tolerance",
         report["max_torque_difference"] > TORQUE_TOLERANCE)) if failed]
    report["passed"] = not report["failures"]
    return report
