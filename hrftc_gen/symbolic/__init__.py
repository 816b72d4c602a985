"""The symbolic model and laws, in CasADi: the arm (eq. 43's A465 or a URDF's), the
estimators, the control laws, the controller that wires them, the generator config they are
built from, and the input contract of the C they become. Imports nothing of the later stages."""
