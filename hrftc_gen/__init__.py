"""hrftc_gen: hybrid robust fault-tolerant control of the A465 arm, from CasADi to verified C99."""

__version__ = "0.1.0"
