"""The generator's configuration: what `hrftc-gen generate --config FILE` reads.

    [parameters]          # overrides of Table 1, any of b1..b17
    b10 = 0.78
    [discretisation]
    Te = 0.001            # sample period, s
    substeps = 1          # RK4 steps per sample
    [filter]              # sigma-point filter options (hrftc_gen.estimation.FilterOptions)
    alpha = 0.15
    forgetting = 0.999
    integrator = "rk4"    # the filter's model for the mean: "rk4", "heun" or "euler"
    covariance_integrator = "euler"  # ... for the sigma points' spread and the loss signature
    [control]             # weights and gains of the laws (hrftc_gen.control.ControlOptions)
    hinf_bandwidth = 8.0
    ntsm_gain = 40.0

Every key has a default (Table 1, Te = 1 ms, one RK4 step per sample, the documented
weights and gains), so no file at all is the paper's arm and our controller. Unknown keys,
wrong types, values out of range and weights for which no H∞ controller exists are errors.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .control import ControlOptions, design_hinf
from .estimation import FilterOptions
from .model import A465, INTEGRATORS, A465Parameters, Discretisation
from .tomlfile import TableReader, load_toml

SECTIONS = ("parameters", "discretisation", "filter", "control")
#: Filter options a config may set (the variant switches `joint`, `adaptive` are not options).
FILTER_KEYS = ("alpha", "beta", "kappa", "forgetting", "noise_floor", "jump_memories",
               "jump_threshold", "jump_coupling", "jump_nis_tolerance", "jump_slack",
               "jump_isolation", "pivot_floor", "gate_bound", "gate_patience", "stale_check",
               "integrator", "covariance_integrator")


@dataclass(frozen=True)
class GeneratorConfig:
    parameters: A465Parameters = field(default_factory=A465Parameters)
    discretisation: Discretisation = field(default_factory=Discretisation)
    filter: FilterOptions = field(default_factory=FilterOptions)
    control: ControlOptions = field(default_factory=ControlOptions)

    def plant(self) -> A465:
        return A465(self.parameters, self.discretisation)

    def as_dict(self) -> dict:
        filter_options = {name: value for name, value in dataclasses.asdict(self.filter).items()
                          if name in FILTER_KEYS}
        filter_options["jump_memories"] = list(self.filter.jump_memories)
        filter_options["gate_patience"] = list(self.filter.gate_patience)
        return {"parameters": self.parameters.as_dict(),
                "discretisation": dataclasses.asdict(self.discretisation),
                "filter": filter_options,
                "control": dataclasses.asdict(self.control)}

    def sha256(self) -> str:
        """Hash of the resolved configuration (defaults filled in), for the manifest."""
        canonical = json.dumps(self.as_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(canonical.encode()).hexdigest()


def config_from_dict(data: dict, where: str) -> GeneratorConfig:
    """Check ``data`` (a parsed TOML document or a manifest's copy) and build the config."""
    root = TableReader(data, where)
    root.reject_unknown(SECTIONS)

    section = root.sub("parameters")
    section.reject_unknown(A465Parameters.names())
    defaults = A465Parameters()
    parameters = A465Parameters(**{name: section.number(name, getattr(defaults, name))
                                   for name in A465Parameters.names()})

    section = root.sub("discretisation")
    section.reject_unknown(("Te", "substeps"))
    discretisation = Discretisation(
        Te=section.number("Te", Discretisation.Te, low=0.0, low_open=True, high=0.1),
        substeps=section.integer("substeps", Discretisation.substeps, low=1, high=100))

    section = root.sub("filter")
    section.reject_unknown(FILTER_KEYS)
    d = FilterOptions()
    memories = section.vector("jump_memories", d.jump_memories, low=0.0, high=0.9999,
                              min_size=1, max_size=4)
    filter_options = FilterOptions(
        alpha=section.number("alpha", d.alpha, low=0.0, low_open=True, high=1.0),
        beta=section.number("beta", d.beta, low=d.alpha ** 2),
        kappa=section.number("kappa", d.kappa, low=0.0),
        forgetting=section.number("forgetting", d.forgetting, low=0.0, low_open=True,
                                  high=0.99999),
        noise_floor=section.number("noise_floor", d.noise_floor, low=0.0, low_open=True,
                                   high=1.0),
        jump_memories=memories,
        jump_threshold=section.number("jump_threshold", d.jump_threshold, low=1.0),
        jump_coupling=section.number("jump_coupling", d.jump_coupling, low=0.0, high=1.0),
        jump_nis_tolerance=section.number("jump_nis_tolerance", d.jump_nis_tolerance, low=1.0),
        jump_slack=section.number("jump_slack", d.jump_slack, low=0.0, high=10.0),
        jump_isolation=section.number("jump_isolation", d.jump_isolation, low=0.0),
        pivot_floor=section.number("pivot_floor", d.pivot_floor, low=0.0, low_open=True,
                                   high=1e-3),
        gate_bound=section.number("gate_bound", d.gate_bound, low=1.0),
        gate_patience=section.integers("gate_patience", d.gate_patience, size=6, low=0,
                                       high=10 ** 9),
        stale_check=section.boolean("stale_check", d.stale_check),
        integrator=section.choice("integrator", d.integrator, tuple(INTEGRATORS)),
        covariance_integrator=section.choice("covariance_integrator", d.covariance_integrator,
                                             tuple(INTEGRATORS)))
    config = GeneratorConfig(parameters, discretisation, filter_options,
                             _control_options(root.sub("control")))
    _check_mass_matrix_invertible(config, where)
    design_hinf(config.control, config.discretisation.Te, where)
    return config


def load_config(path: str | Path | None) -> GeneratorConfig:
    """The configuration in ``path``, or the defaults when ``path`` is None."""
    if path is None:
        return GeneratorConfig()
    return config_from_dict(load_toml(path), str(path))


def _check_mass_matrix_invertible(config: GeneratorConfig, where: str) -> None:
    # D depends on θ2, θ3 only. A parameter set whose det D reaches zero on a fine grid gives a
    # plant that neither the filter's model nor the linearising controller can invert.
    grid = np.linspace(-np.pi, np.pi, 73)
    t2, t3 = np.meshgrid(grid, grid)
    theta = np.vstack([np.zeros(t2.size), t2.ravel(), t3.ravel()])
    D = np.asarray(config.plant().mass_matrix.map(theta.shape[1])(theta))
    D = D.reshape(3, theta.shape[1], 3).transpose(1, 0, 2)  # (N, 3, 3)
    det = np.linalg.det(D)
    if not (np.all(det > 0) and np.all(D[:, 0, 0] > 0)):
        raise InputError(f"{where}: parameters: expected values for which the mass matrix D(θ)"
                         f" is invertible for every θ, got min det D = {det.min():.3g}")


def _control_options(section: TableReader) -> ControlOptions:
    d = ControlOptions()
    section.reject_unknown([f.name for f in dataclasses.fields(ControlOptions)])
    positive = {name: section.number(name, getattr(d, name), low=0.0, low_open=True)
                for name in ("hinf_bandwidth", "hinf_disturbance", "hinf_effort",
                             "hinf_noise_position", "hinf_noise_velocity", "ntsm_beta",
                             "ntsm_gain", "ntsm_boundary", "smc_lambda", "smc_gain",
                             "smc_boundary", "switch_band", "switch_recovery_rate")}
    p = section.integer("ntsm_p", d.ntsm_p, low=1, high=99)
    q = section.integer("ntsm_q", d.ntsm_q, low=1, high=99)
    if p % 2 == 0 or q % 2 == 0 or not 1 < p / q < 2:
        raise InputError(f"{section.where}: control.ntsm_p, control.ntsm_q: expected odd integers"
                         f" with 1 < p/q < 2 (eq. 34), got p = {p}, q = {q}")
    return ControlOptions(
        **positive, ntsm_p=p, ntsm_q=q,
        hinf_peak=section.number("hinf_peak", d.hinf_peak, low=1.0, low_open=True),
        hinf_steady_error=section.number("hinf_steady_error", d.hinf_steady_error, low=0.0,
                                         low_open=True, high=0.5),
        hinf_gamma_margin=section.number("hinf_gamma_margin", d.hinf_gamma_margin, low=1.0,
                                         low_open=True, high=100.0),
        loss_bound=section.number("loss_bound", d.loss_bound, low=0.0, high=0.99))
