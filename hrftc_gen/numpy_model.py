"""A CasADi SX Function as numpy code: the same expression graph, one numpy operation per
CasADi instruction, on arrays (a batch along the last axis) or on scalars.

This is what a user without the generated C would run: the comparators of ``hrftc-gen bench``
(filterpy's UKF and a vectorised numpy UKF) evaluate the plant through it, so they run exactly
the model the C was generated from, not a second copy of eq. (43).
"""

from __future__ import annotations

from typing import Callable

import casadi as ca
import numpy as np

_BINARY = {ca.OP_ADD: "({0} + {1})", ca.OP_SUB: "({0} - {1})", ca.OP_MUL: "({0} * {1})",
           ca.OP_DIV: "({0} / {1})", ca.OP_POW: "np.power({0}, {1})",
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
          ca.OP_ASSIGN: "{0}"}


def numpy_source(f: ca.Function, name: str = "evaluate") -> str:
    """Python source of ``def name(*inputs)`` returning f's outputs as lists of nonzeros."""
    if not f.is_a("SXFunction"):
        f = f.expand()
    lines = [f"def {name}(*inputs):",
             "    out = " + repr([[0.0] * f.nnz_out(i) for i in range(f.n_out())])]
    for k in range(f.n_instructions()):
        op, result, args = f.instruction_id(k), f.instruction_output(k), f.instruction_input(k)
        if op == ca.OP_INPUT:
            lines.append(f"    w{result[0]} = inputs[{args[0]}][{args[1]}]")
        elif op == ca.OP_OUTPUT:
            lines.append(f"    out[{result[0]}][{result[1]}] = w{args[0]}")
        elif op == ca.OP_CONST:
            lines.append(f"    w{result[0]} = {f.instruction_constant(k)!r}")
        elif op in _BINARY:
            lines.append(f"    w{result[0]} = " + _BINARY[op].format(f"w{args[0]}", f"w{args[1]}"))
        elif op in _UNARY:
            lines.append(f"    w{result[0]} = " + _UNARY[op].format(f"w{args[0]}"))
        else:
            raise NotImplementedError(f"{f.name()}: CasADi operation {op} has no numpy spelling")
    lines.append("    return out")
    return "\n".join(lines) + "\n"


def numpy_function(f: ca.Function) -> Callable:
    """``f`` as a Python callable: each input a sequence of its nonzeros (each a scalar or an
    array over a batch), each output a list of nonzeros."""
    namespace = {"np": np}
    exec(compile(numpy_source(f), f"<numpy {f.name()}>", "exec"), namespace)
    return namespace["evaluate"]
