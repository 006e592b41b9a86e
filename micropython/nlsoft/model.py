"""The recursive child model h and its weights file (mirrors nlsoft_min/model.py).

Paper, "Step 2: Learning the model": h maps x = [tau (n_d*m), alpha (d_d*n), l (w)] to
y_hat (n,) [mm], with the normalisation x_n = (x - x_offset) / x_scale in and
y_hat = y_offset + y_scale * h_n(x_n) out. ``load_model`` reads and checks the same
weights/*.json files the trainer writes (plain JSON, which MicroPython's json reads).
The host's training, saving and float32 conversion are not needed on the board.
"""

import json

from nlsoft.backend import FLOAT, np
from nlsoft.errors import InputError
from nlsoft.layers import as_dtype, make_layer, n_params

M_INPUTS, N_OUTPUTS, W_SENSORS = 2, 3, 11  # m, n, w of the paper
FORMAT = "nlsoft-min-weights"
FORMAT_VERSION = 1
FLASH_LIMIT_BYTES = 2300  # the design limit: the paper's largest model is 2.22 kB
# Largest n_d and d_d a weights file may ask for (the architectures here use 1 to 3): the
# model is built before its layers are read, and n_d = 1e8 asked for more memory than
# any machine has.
MAX_DELAYS = 1000
# The board stores and computes every number of a weights file in float32: beyond its
# largest value a number is inf there, and a scale below its smallest normal one
# divides by (almost) zero; in float64 such files gave inf and NaN predictions.
FLOAT32_MAX = 3.4028234663852886e38
FLOAT32_TINY = 1.1754943508222875e-38

# Each layer spec: (kind, units, activation); activation is None for recurrent layers.
ARCHITECTURES = {
    "fc": {"n_d": 3, "d_d": 3, "layers": [("dense", 8, "relu"), ("dense", 3, "tanh")]},
    "gru": {"n_d": 2, "d_d": 2,
            "layers": [("gru", 5, None), ("dense", 5, "relu"), ("dense", 3, "linear")]},
    "lstm": {"n_d": 2, "d_d": 1,
             "layers": [("lstm", 5, None), ("dense", 5, "tanh"), ("dense", 3, "tanh")]},
}
GATE_ORDER = {"gru": "r,z,n", "lstm": "i,f,g,o"}  # PyTorch's, recorded in the file
PARAM_SHAPES = {  # shapes of each layer's arrays, from (n_in, units)
    "dense": lambda i, u: {"weight": (u, i), "bias": (u,)},
    "gru": lambda i, u: {"weight_ih": (3 * u, i), "weight_hh": (3 * u, u),
                         "bias_ih": (3 * u,), "bias_hh": (3 * u,)},
    "lstm": lambda i, u: {"weight_ih": (4 * u, i), "weight_hh": (4 * u, u),
                          "bias_ih": (4 * u,), "bias_hh": (4 * u,)},
}


def input_size(n_d: int, d_d: int) -> int:
    """p = n_d*m + d_d*n + w, the length of the flattened model input."""
    return n_d * M_INPUTS + d_d * N_OUTPUTS + W_SENSORS


class RecursiveModel:
    """The child model h with its normalisation; see the module docstring."""

    def __init__(self, architecture: str, n_d: int | None = None, d_d: int | None = None,
                 dtype=FLOAT, carry_state: bool = False):  # MP: no seed
        if architecture not in ARCHITECTURES:
            raise InputError(f"unknown model {architecture!r}: choose one of "
                             f"{', '.join(ARCHITECTURES)}")
        spec = ARCHITECTURES[architecture]
        self.architecture = architecture
        self.n_d = spec["n_d"] if n_d is None else int(n_d)
        self.d_d = spec["d_d"] if d_d is None else int(d_d)
        self.p = input_size(self.n_d, self.d_d)
        self.dtype = dtype
        self.carry_state = carry_state
        # MP: no random initialisation: load_model fills the layers
        self.layers = []
        n_in = self.p
        for kind, units, activation in spec["layers"]:
            if kind == "dense":
                layer = make_layer(kind, n_in=n_in, n_out=units, activation=activation,
                                   dtype=dtype)  # MP: no rng
            else:
                layer = make_layer(kind, n_in=n_in, n_hidden=units, dtype=dtype)  # MP: no rng
            self.layers.append(layer)
            n_in = units
        self.x_offset = np.zeros(self.p, dtype=dtype)  # (p,)
        self.x_scale = np.ones(self.p, dtype=dtype)  # (p,)
        self.y_offset = np.zeros(N_OUTPUTS, dtype=dtype)  # (n,) [mm]
        self.y_scale = np.ones(N_OUTPUTS, dtype=dtype)  # (n,) [mm]
        self.provenance: dict = {}

    # ---------------------------------------------------------------- sizes
    @property
    def n_params(self) -> int:
        """Weights and biases of all layers (normalisation constants not counted)."""
        return sum(n_params(layer) for layer in self.layers)

    @property
    def flash_bytes(self) -> int:
        """Bytes of the parameters stored as float32."""
        return 4 * self.n_params

    # ---------------------------------------------------------------- forward / backward
    def forward_normalised(self, x_n, states=None, copy=True):
        """h_n on normalised inputs x_n (B, p) -> (out (B, n), new states, caches).

        Only the first layer copies its input, and only with ``copy`` (the caches keep
        it): the others get arrays the layer before made, so a GRU's or LSTM's new state
        h' is also the next layer's cached input (neither is changed in place).
        ``copy=False`` is for an x_n nothing else holds, as ``normalise`` returns.
        """
        if states is None:
            states = [None] * len(self.layers)
        a, new_states, caches = x_n, [], []
        for layer, state in zip(self.layers, states):
            a, new_state, cache = layer.forward(a, state, copy)
            copy = False
            new_states.append(new_state)
            caches.append(cache)
        return a, new_states, caches

    def backward_normalised(self, d_out, caches, d_states=None, need_grads=True):
        """Back through the layers: d_out (B, n) -> (dx_n (B, p), d_states_prev, grads).

        ``need_grads=False`` skips the parameter gradients (grads entries are None).
        """
        if d_states is None:
            d_states = [None] * len(self.layers)
        grads, d_prev = [None] * len(self.layers), [None] * len(self.layers)
        d = d_out
        for i in range(len(self.layers) - 1, -1, -1):
            d, d_prev[i], grads[i] = self.layers[i].backward(d, d_states[i], caches[i],
                                                             need_grads)
        return d, d_prev, grads

    def normalise(self, x):
        """Raw inputs (B, p) -> x_n (B, p), a new array in the model's dtype."""
        x_n = as_dtype(x, self.dtype) - self.x_offset  # (B, p)
        x_n /= self.x_scale
        return x_n

    def step(self, x, states=None):
        """One call of h on raw inputs x (B, p) -> (y_hat (B, n) [mm], new states).

        The states come back so a caller with ``carry_state`` can pass them to the next
        call; without it every call starts from zero states (the default, as the
        authors' models did).
        """
        if not self.carry_state:
            states = None
        out, new_states, _ = self.forward_normalised(self.normalise(x), states, False)
        y_hat = self.y_scale * out  # (B, n) [mm]
        y_hat += self.y_offset
        return y_hat, new_states

    # ---------------------------------------------------------------- parameters
    def set_normalisation(self, x_offset, x_scale, y_offset, y_scale):
        self.x_offset = np.array(x_offset, dtype=self.dtype)
        self.x_scale = np.array(x_scale, dtype=self.dtype)
        self.y_offset = np.array(y_offset, dtype=self.dtype)
        self.y_scale = np.array(y_scale, dtype=self.dtype)


# -------------------------------------------------------------------- weights file
def load_model(path, dtype=FLOAT) -> RecursiveModel:
    """Read and validate a weights file; any problem raises InputError naming the file."""
    # MP: path is a str (no pathlib)
    try:
        with open(path) as f:  # MP: no pathlib
            text = f.read()  # MP: no pathlib
    except OSError as e:
        raise InputError(f"{path}: cannot read weights file ({e})") from None  # MP: no strerror
    except UnicodeError:  # MP: MicroPython's name for the decoding error
        raise InputError(f"{path}: not a weights file (not text)") from None
    try:
        doc = json.loads(text)  # MP: MicroPython's json rejects NaN and Infinity itself
    except ValueError as e:
        raise InputError(f"{path}: not valid JSON ({e})") from None
    # MP: MicroPython's json does not recurse: nothing nests too deeply for it
    return model_from_dict(doc, path, dtype)


def _need(doc, key, kind, where):
    if not isinstance(doc, dict) or key not in doc:
        raise InputError(f"{where}: missing key '{key}'")
    value = doc[key]
    if kind is int and (isinstance(value, bool) or not isinstance(value, int)):
        raise InputError(f"{where}: '{key}' must be an integer, got {value!r}")
    if kind is not int and not isinstance(value, kind):
        raise InputError(f"{where}: '{key}' must be {kind.__name__}, got {type(value).__name__}")
    return value


def is_numbers(value, depth=2) -> bool:
    """True for a number (not true/false) or lists of them, ``depth`` levels deep at most
    (the arrays are 1-D or 2-D): np.array would also take text, null and booleans."""
    if isinstance(value, list):
        if depth == 0:
            return False
        for v in value:
            if not is_numbers(v, depth - 1):
                return False
        return True
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _array(value, shape, where, dtype):
    if not is_numbers(value):
        raise InputError(f"{where}: not an array of numbers of shape {shape}")
    try:
        arr = np.array(value, dtype=dtype)  # MP: one float type
    except (TypeError, ValueError, OverflowError):  # ragged, or an integer beyond float
        raise InputError(f"{where}: not an array of numbers of shape {shape}") from None
    if arr.shape != tuple(shape):
        raise InputError(f"{where}: shape {arr.shape}, expected {tuple(shape)}")
    # np.isfinite too: a float32 board may read FLOAT32_MAX itself as inf
    if not (np.all(np.isfinite(arr)) and np.all(np.abs(arr) <= FLOAT32_MAX)):
        raise InputError(f"{where}: a value that is not finite or beyond "
                         f"+/-{FLOAT32_MAX:.3g}, float32's range (the board's)")
    return np.array(arr, dtype=dtype)


def model_from_dict(doc, path, dtype=FLOAT) -> RecursiveModel:
    """Validate a parsed weights file and build the model; errors name ``path``."""
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise InputError(f"{path}: not an nlsoft-min weights file (no \"format\": \"{FORMAT}\")")
    version = _need(doc, "format_version", int, path)
    if version != FORMAT_VERSION:
        raise InputError(f"{path}: format_version {version} is not supported "
                         f"(this nlsoft-min reads {FORMAT_VERSION})")
    arch = _need(doc, "architecture", str, path)
    if arch not in ARCHITECTURES:
        raise InputError(f"{path}: unknown architecture {arch!r} "
                         f"(expected one of {', '.join(ARCHITECTURES)})")
    for key, value in (("m", M_INPUTS), ("n", N_OUTPUTS), ("w", W_SENSORS)):
        if _need(doc, key, int, path) != value:
            raise InputError(f"{path}: '{key}' is {doc[key]}, this nlsoft-min needs {value}")
    n_d, d_d = _need(doc, "n_d", int, path), _need(doc, "d_d", int, path)
    if not (1 <= n_d <= MAX_DELAYS and 1 <= d_d <= MAX_DELAYS):
        raise InputError(f"{path}: n_d and d_d must be in 1 .. {MAX_DELAYS}, got {n_d}, {d_d}")
    p = _need(doc, "p", int, path)
    if p != input_size(n_d, d_d):
        raise InputError(f"{path}: p = {p} but n_d*m + d_d*n + w = {input_size(n_d, d_d)}")
    carry_state = doc.get("carry_state", False)
    if not isinstance(carry_state, bool):
        raise InputError(f"{path}: 'carry_state' must be true or false, got {carry_state!r}")
    model = RecursiveModel(arch, n_d, d_d, dtype=dtype, carry_state=carry_state)
    layers = _need(doc, "layers", list, path)
    spec = ARCHITECTURES[arch]["layers"]
    if len(layers) != len(spec):
        raise InputError(f"{path}: {len(layers)} layers, architecture {arch!r} has {len(spec)}")
    n_in = p
    for i, (entry, (kind, units, activation), layer) in enumerate(zip(layers, spec, model.layers)):
        where = f"{path}: layers[{i}]"
        if _need(entry, "kind", str, where) != kind:
            raise InputError(f"{where}: unknown or misplaced layer kind {entry['kind']!r} "
                             f"(architecture {arch!r} has {kind!r} here)")
        if _need(entry, "units", int, where) != units or _need(entry, "n_in", int, where) != n_in:
            raise InputError(f"{where}: shape ({entry['n_in']} in, {entry['units']} units), "
                             f"expected ({n_in} in, {units} units)")
        if activation is not None and entry.get("activation") != activation:
            raise InputError(f"{where}: activation {entry.get('activation')!r}, "
                             f"expected {activation!r}")
        if kind in GATE_ORDER and entry.get("gate_order") != GATE_ORDER[kind]:
            raise InputError(f"{where}: gate_order {entry.get('gate_order')!r}, "
                             f"expected {GATE_ORDER[kind]!r}")
        params = _need(entry, "params", dict, where)
        shapes = PARAM_SHAPES[kind](n_in, units)
        unexpected = sorted(set(params) - set(shapes))
        if unexpected:
            raise InputError(f"{where}: unexpected parameter '{unexpected[0]}'")
        for name, shape in shapes.items():
            value = _need(params, name, list, f"{where}.params")
            layer.params[name] = _array(value, shape, f"{where}.params.{name}", dtype)
        n_in = units
    norm = _need(doc, "normalisation", dict, path)
    arrays = []
    for key, size in (("x_offset", p), ("x_scale", p), ("y_offset_mm", N_OUTPUTS),
                      ("y_scale_mm", N_OUTPUTS)):
        value = _need(norm, key, list, f"{path}: normalisation")
        arrays.append(_array(value, (size,), f"{path}: normalisation.{key}", dtype))
    for key, scale in (("x_scale", arrays[1]), ("y_scale_mm", arrays[3])):
        if np.any(scale < FLOAT32_TINY):
            raise InputError(f"{path}: normalisation.{key}: scales must be positive (at "
                             f"least {FLOAT32_TINY:.3g}, float32's smallest normal number)")
    for i in range(N_OUTPUTS):  # the output range, where the controller checks references
        if abs(float(arrays[2][i])) + float(arrays[3][i]) > FLOAT32_MAX:
            raise InputError(f"{path}: normalisation: y_offset_mm -/+ y_scale_mm of output {i} "
                             f"reaches beyond float32's range (+/-{FLOAT32_MAX:.3g})")
    model.set_normalisation(*arrays)
    count = _need(doc, "n_params", int, path)
    if count != model.n_params:
        raise InputError(f"{path}: n_params says {count}, the arrays hold {model.n_params}")
    provenance = doc.get("provenance", {})
    model.provenance = provenance if isinstance(provenance, dict) else {}
    return model
