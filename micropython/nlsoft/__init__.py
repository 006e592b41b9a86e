"""nlsoft: the MicroPython/ulab port of nlsoft-min's run-time path (see ../README.md).

Modules mirror nlsoft_min's, line for line: layers, model, predictor, derivatives,
cost, solver, controller; ``backend`` picks the array library.
"""
