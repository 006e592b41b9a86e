"""The array backend, chosen once at import: ulab, numpy, or the pure-Python one.

- ``ulab.numpy`` on a ulab firmware (the fast path on an ESP32; float32 there);
- ``numpy`` under CPython (the mirror and golden tests run the port this way);
- ``nlsoft.purenp`` on stock MicroPython firmware, which has no ulab: slower, same
  results.

Under CPython the environment variable NLSOFT_BACKEND=purenp forces the pure-Python
backend (the tests use it to check it against numpy). ``FLOAT`` is the backend's
float dtype, ``NAME`` says which backend was chosen.
"""

try:
    from ulab import numpy as np

    FLOAT = np.float
    NAME = "ulab"
except ImportError:
    try:
        import os

        _wanted = os.getenv("NLSOFT_BACKEND")
    except (ImportError, AttributeError):  # MicroPython's os has no getenv
        _wanted = None
    try:
        if _wanted == "purenp":
            raise ImportError("NLSOFT_BACKEND=purenp")
        import numpy as np

        FLOAT = np.float64
        NAME = "numpy"
    except ImportError:
        from nlsoft import purenp as np

        FLOAT = np.float64
        NAME = "purenp"
