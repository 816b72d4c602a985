"""Studies built on runs: campaigns and their reports, the excitation measure, calibrate,
the soak, bench. Imports every earlier stage; only the CLI imports it."""
