"""Emission and build: the registry of what is generated, CasADi's C and the jinja2 glue,
the batch engine's lanes, the FMUs, the host build, and verify (the C against its symbolic
twin). Imports the symbolic stage only."""
