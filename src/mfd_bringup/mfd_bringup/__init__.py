"""Bringing the suite up: `mfd-suite` (simulator, coordinator and recorder as processes, `suite`),
the child-process plumbing it uses (`processes`); the launch file is the package's launch/."""
