"""A CasADi SX Function's instruction list spelled in other forms than CasADi's own C.

- numpy (:func:`numpy_function`): one numpy operation per CasADi instruction, on arrays (a
  batch along the last axis) or on scalars. What a user without the generated C would run:
  the comparators of ``hrftc-gen bench`` (filterpy's UKF, a vectorised numpy UKF) evaluate
  the plant through it, so they run exactly the model the C was generated from.
- C over lanes (:func:`lanes_c_source`): every instruction applied to HRFTC_LANES independent
  runs at once (structure of arrays), so the compiler turns each into vector instructions. The
  batch engine's vector loops run on it; each operation is the one CasADi's C performs, in the
  same order, so a lane computes the bits of a call of the generated step (to rounding where
  sin and cos come from glibc's vector versions).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import casadi as ca
import numpy as np

_BINARY = {ca.OP_ADD: "({0} + {1})", ca.OP_SUB: "({0} - {1})", ca.OP_MUL: "({0} * {1})",
           ca.OP_DIV: "({0} / {1})", ca.OP_POW: "np.power({0}, {1})",
           ca.OP_CONSTPOW: "np.power({0}, {1})",
           ca.OP_FMAX: "np.fmax({0}, {1})", ca.OP_FMIN: "np.fmin({0}, {1})",
           ca.OP_ATAN2: "np.arctan2({0}, {1})",
           ca.OP_LT: "1.0 * ({0} < {1})", ca.OP_LE: "1.0 * ({0} <= {1})",
           ca.OP_EQ: "1.0 * ({0} == {1})", ca.OP_NE: "1.0 * ({0} != {1})",
           ca.OP_AND: "1.0 * np.logical_and({0}, {1})", ca.OP_OR: "1.0 * np.logical_or({0}, {1})",
           ca.OP_IF_ELSE_ZERO: "np.where({0} != 0, {1}, 0.0)"}
_UNARY = {ca.OP_NEG: "(-{0})", ca.OP_SQ: "({0} * {0})", ca.OP_TWICE: "(2.0 * {0})",
          ca.OP_SIN: "np.sin({0})", ca.OP_COS: "np.cos({0})", ca.OP_TAN: "np.tan({0})",
          ca.OP_SQRT: "np.sqrt({0})", ca.OP_EXP: "np.exp({0})", ca.OP_LOG: "np.log({0})",
          ca.OP_FABS: "np.abs({0})", ca.OP_NOT: "1.0 * np.logical_not({0})",
          ca.OP_INV: "(1.0 / {0})", ca.OP_SIGN: "np.sign({0})", ca.OP_ASSIGN: "{0}",
          ca.OP_TANH: "np.tanh({0})"}


@dataclass(frozen=True)
class Spelling:
    """How one language writes each kind of CasADi instruction (``{r}`` the result's work slot,
    ``{i}``, ``{k}`` an input's index and nonzero, ``{j}`` an output's)."""

    language: str
    input: str
    output: str
    constant: Callable[[float], str]
    binary: dict
    unary: dict
    indent: str
    end: str = ""


def _statements(f: ca.Function, spelling: Spelling) -> list[str]:
    """f's instructions in order, one statement each, work slot n spelled ``wn``."""
    lines = []
    for k in range(f.n_instructions()):
        op, result, args = f.instruction_id(k), f.instruction_output(k), f.instruction_input(k)
        w = [f"w{a}" for a in args]
        if op == ca.OP_INPUT:
            text = spelling.input.format(r=f"w{result[0]}", i=args[0], k=args[1])
        elif op == ca.OP_OUTPUT:
            text = spelling.output.format(j=result[0], k=result[1], a=w[0])
        elif op == ca.OP_CONST:
            text = f"w{result[0]} = {spelling.constant(f.instruction_constant(k))}"
        elif op in spelling.binary:
            text = f"w{result[0]} = " + spelling.binary[op].format(w[0], w[1])
        elif op in spelling.unary:
            text = f"w{result[0]} = " + spelling.unary[op].format(w[0])
        else:
            raise NotImplementedError(f"{f.name()}: CasADi operation {op} has no"
                                      f" {spelling.language} spelling")
        lines.append(spelling.indent + text + spelling.end)
    return lines


NUMPY = Spelling("numpy", "{r} = inputs[{i}][{k}]", "out[{j}][{k}] = {a}",
                 lambda value: repr(float(value)), _BINARY, _UNARY, "    ")


def numpy_source(f: ca.Function, name: str = "evaluate") -> str:
    """Python source of ``def name(*inputs)`` returning f's outputs as lists of nonzeros."""
    f = _sx(f)
    lines = [f"def {name}(*inputs):",
             "    out = " + repr([[0.0] * f.nnz_out(i) for i in range(f.n_out())])]
    lines += _statements(f, NUMPY)
    lines.append("    return out")
    return "\n".join(lines) + "\n"


def _sx(f: ca.Function) -> ca.Function:
    return f if f.is_a("SXFunction") else f.expand()


def numpy_function(f: ca.Function) -> Callable:
    """``f`` as a Python callable: each input a sequence of its nonzeros (each a scalar or an
    array over a batch), each output a list of nonzeros."""
    namespace = {"np": np}
    exec(compile(numpy_source(f), f"<numpy {f.name()}>", "exec"), namespace)
    return namespace["evaluate"]


#: How the lanes call tanh (a URDF joint's smoothed Coulomb friction,
#: hrftc_gen.symbolic.urdf), which batch_engine.c declares only where a step's C uses it.
LANE_TANH = "hrftc_lane_tanh("

# Spellings over hrftc_lane, a vector of HRFTC_LANES hrftc_real (GCC's vector extension,
# declared in batch_engine.c with the helpers named here): arithmetic is native; comparisons
# give masks, turned into 0/1 or used to select; libm's functions are applied lane by lane.
_C_BINARY = {ca.OP_ADD: "{0} + {1}", ca.OP_SUB: "{0} - {1}", ca.OP_MUL: "{0} * {1}",
             ca.OP_DIV: "{0} / {1}", ca.OP_POW: "hrftc_lane_pow({0}, {1})",
             ca.OP_CONSTPOW: "hrftc_lane_pow({0}, {1})",
             # fmax/fmin as C99 defines them: a NaN operand gives the other.
             ca.OP_FMAX: "hrftc_lane_select(({0} >= {1}) | ({1} != {1}), {0}, {1})",
             ca.OP_FMIN: "hrftc_lane_select(({0} <= {1}) | ({1} != {1}), {0}, {1})",
             ca.OP_LT: "hrftc_lane_bool({0} < {1})", ca.OP_LE: "hrftc_lane_bool({0} <= {1})",
             ca.OP_EQ: "hrftc_lane_bool({0} == {1})", ca.OP_NE: "hrftc_lane_bool({0} != {1})",
             ca.OP_AND: "hrftc_lane_bool(({0} != hrftc_lane_zero) & ({1} != hrftc_lane_zero))",
             ca.OP_OR: "hrftc_lane_bool(({0} != hrftc_lane_zero) | ({1} != hrftc_lane_zero))",
             ca.OP_IF_ELSE_ZERO: "hrftc_lane_select({0} != hrftc_lane_zero, {1}, hrftc_lane_zero)"}
_C_UNARY = {ca.OP_NEG: "-{0}", ca.OP_SQ: "{0} * {0}", ca.OP_TWICE: "{0} + {0}",
            ca.OP_SIN: "hrftc_lane_sin({0})", ca.OP_COS: "hrftc_lane_cos({0})",
            ca.OP_TAN: "hrftc_lane_tan({0})", ca.OP_SQRT: "hrftc_lane_sqrt({0})",
            ca.OP_EXP: "hrftc_lane_exp({0})", ca.OP_LOG: "hrftc_lane_log({0})",
            ca.OP_FABS: "hrftc_lane_fabs({0})", ca.OP_NOT: "hrftc_lane_bool({0} == hrftc_lane_zero)",
            ca.OP_TANH: LANE_TANH + "{0})",
            ca.OP_INV: "hrftc_lane_one / {0}", ca.OP_ASSIGN: "{0}",
            # CasADi's casadi_sign: -1, 1, or x itself (0 and NaN).
            ca.OP_SIGN: "hrftc_lane_select({0} < hrftc_lane_zero, -hrftc_lane_one,"
                        " hrftc_lane_select({0} > hrftc_lane_zero, hrftc_lane_one, {0}))"}


def _c_constant(value: float) -> str:
    value = float(value)
    if math.isnan(value):
        return "NAN"
    if math.isinf(value):
        return "INFINITY" if value > 0 else "-INFINITY"
    return repr(value)


LANES_C = Spelling("C", "{r} = in[{i}][{k}]", "out[{j}][{k}] = {a}",
                   lambda value: f"hrftc_lane_splat({_c_constant(value)})", _C_BINARY, _C_UNARY,
                   "  ", ";")


def lanes_c_source(f: ca.Function, name: str) -> str:
    """C of ``static void name(const hrftc_lane* const* in, hrftc_lane* const* out)``: input
    i's nonzero k is ``in[i][k]``, output j's ``out[j][k]``."""
    f = _sx(f)
    # CasADi's work slots as local variables (as its own C has them): the compiler keeps what it
    # can in registers instead of storing every result to a work array.
    slots = lanes_work_size(f)
    lines = [f"/* {f.name()} over HRFTC_LANES runs: {f.n_instructions()} instructions. */",
             f"static void {name}(const hrftc_lane* const* in, hrftc_lane* const* out) {{"]
    for start in range(0, slots, 12):
        lines.append("  hrftc_lane " + ", ".join(f"w{i}" for i in range(start, min(slots, start + 12)))
                     + ";")
    lines += _statements(f, LANES_C)
    lines.append("}")
    return "\n".join(lines) + "\n"


def lanes_work_size(f: ca.Function) -> int:
    return max(1, _sx(f).sz_w())
