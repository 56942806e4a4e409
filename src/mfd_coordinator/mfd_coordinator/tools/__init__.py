"""Tools beside the field node: the solver benchmark `mfd-bench` (`bench`) and the fault-injection
runs `mfd-robustness` (`robustness`). Their libraries are the package's `tools` extra."""
