"""Dense, GRU and LSTM layers: forward and backward, batched (mirrors nlsoft_min/layers.py).

Paper: "Step 2: Learning the model". The equations, notation and conventions are
those of nlsoft_min/layers.py, line for line; the board never trains, so the layers
start as zeros and ``model.load_model`` fills their ``params`` from a weights file.
Every difference from nlsoft_min carries a ``# MP:`` comment.
"""

from nlsoft.backend import FLOAT, np

ACTIVATIONS = ("relu", "tanh", "sigmoid", "linear")


def _sigmoid(a, overwrite=False):
    """Logistic function 1 / (1 + exp(-a)), computed as 0.5 + 0.5 tanh(a / 2).

    The identity is exact; this form never overflows (exp(-a) would for
    a < -709 in float64, a < -88 in float32) and needs only ``tanh``, which ulab
    has. Its absolute error is about one machine epsilon. With ``overwrite`` a is
    halved in place, one array fewer, for an a the caller no longer needs (the
    recurrent cells' gate sums); the result is the same to the bit.
    """
    if overwrite:
        a *= 0.5
        y = np.tanh(a)
    else:
        y = np.tanh(0.5 * a)
    y *= 0.5  # in place, as the layers below: no temporary array per operation
    y += 0.5
    return y


def _activate(a, activation):
    """y = act(a) for one of ACTIVATIONS."""
    if activation == "relu":
        return np.maximum(a, 0.0)
    if activation == "tanh":
        return np.tanh(a)
    if activation == "sigmoid":
        return _sigmoid(a)
    return a  # "linear"


def _activation_backward(dy, a, y, activation):
    """dLoss/da from dLoss/dy for y = act(a); relu'(0) is taken as 0."""
    if activation == "relu":
        return dy * (a > 0.0)
    if activation == "tanh":
        return dy * (1.0 - y * y)
    if activation == "sigmoid":
        return dy * (y * (1.0 - y))
    return dy  # "linear"


def as_dtype(x, dtype):
    """x itself if it is an array of ``dtype``, else x converted (a list, another
    precision): for inputs that are only read, where a copy would be wasted."""
    if getattr(x, "dtype", None) is None or x.dtype != dtype:
        return np.array(x, dtype=dtype)
    return x


class Dense:
    """Fully connected layer (``torch.nn.Linear`` followed by an activation).

    Notation
    - B: batch size; n_in, n_out: input and output sizes
    - x (B, n_in): input
    - W = params["weight"] (n_out, n_in), b = params["bias"] (n_out,)
    - a (B, n_out): pre-activation; y (B, n_out): output
    - act: one of ACTIVATIONS (relu, tanh, sigmoid, linear)

    Equations
        (D1)  a = W x + b
        (D2)  y = act(a)

    The layer has no state: ``forward`` returns None for it and ``backward``
    ignores ``dstate``.
    """

    kind = "dense"

    def __init__(self, n_in, n_out, activation="linear", dtype=FLOAT):  # MP: no rng
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {ACTIVATIONS}, got {activation!r}")
        # MP: no random initialisation on the board: load_model fills the params
        self.n_in = n_in
        self.n_out = n_out
        self.activation = activation
        self.dtype = dtype
        # MP: (no initialisation bound)
        self.params = {
            "weight": np.zeros((n_out, n_in), dtype=dtype),  # MP: zeros, (n_out, n_in)
            "bias": np.zeros(n_out, dtype=dtype),  # MP: zeros, (n_out,)
        }

    def forward(self, x, state=None, copy=True):
        """x (B, n_in) -> (y (B, n_out), None, cache); ``state`` is unused."""
        W, b = self.params["weight"], self.params["bias"]
        if copy:  # the cache must not alias a caller's buffer; a fresh x may skip it
            x = np.array(x, dtype=self.dtype)  # (B, n_in)
        a = np.dot(x, W.T)  # (B, n_out)   (D1), then b in place
        a += b
        y = _activate(a, self.activation)  # (B, n_out)   (D2)
        return y, None, (x, a, y)

    def backward(self, dy, dstate, cache, need_grads=True):
        """dy (B, n_out) -> (dx (B, n_in), None, grads); ``dstate`` is ignored.

        With ``need_grads=False`` only dx is computed (grads is None): what the
        controller's derivatives need, at half the multiply-adds.
        """
        x, a, y = cache
        W = self.params["weight"]
        dy = as_dtype(dy, self.dtype)  # only read: an array of the dtype is not copied
        da = _activation_backward(dy, a, y, self.activation)  # (B, n_out)   from (D2)
        grads = None
        if need_grads:
            grads = {
                "weight": np.dot(da.T, x),  # (n_out, n_in)   from (D1)
                "bias": np.sum(da, axis=0),  # (n_out,)   from (D1)
            }
        dx = np.dot(da, W)  # (B, n_in)   from (D1)
        return dx, None, grads


class GRU:
    """Gated recurrent unit, one time step (PyTorch ``torch.nn.GRU`` equations).

    Notation
    - B: batch size; n_in: input size; H: hidden size (``n_hidden``)
    - x (B, n_in): input; h (B, H): previous hidden state; h' (B, H): new state,
      which is also the output y
    - r, z, n (B, H): reset gate, update gate, candidate state
    - W_ih = params["weight_ih"] (3H, n_in) = [W_ir; W_iz; W_in] (rows in gate order r, z, n)
    - W_hh = params["weight_hh"] (3H, H) = [W_hr; W_hz; W_hn]
    - b_ih = params["bias_ih"] (3H,) = [b_ir; b_iz; b_in], b_hh = params["bias_hh"] (3H,)
    - sigma: logistic sigmoid; *: elementwise product

    Equations
        (G1)  r  = sigma(W_ir x + b_ir + W_hr h + b_hr)
        (G2)  z  = sigma(W_iz x + b_iz + W_hz h + b_hz)
        (G3)  n  = tanh(W_in x + b_in + r * (W_hn h + b_hn))
        (G4)  h' = (1 - z) * n + z * h
    """

    kind = "gru"

    def __init__(self, n_in, n_hidden, dtype=FLOAT):  # MP: no rng
        # MP: no random initialisation on the board: load_model fills the params
        self.n_in = n_in
        self.n_hidden = n_hidden
        self.n_out = n_hidden  # the output is the new hidden state h'
        self.dtype = dtype
        H = n_hidden
        # MP: (no initialisation bound)
        self.params = {
            "weight_ih": np.zeros((3 * H, n_in), dtype=dtype),  # MP: zeros, (3H, n_in)
            "weight_hh": np.zeros((3 * H, H), dtype=dtype),  # MP: zeros, (3H, H)
            "bias_ih": np.zeros(3 * H, dtype=dtype),  # MP: zeros, (3H,)
            "bias_hh": np.zeros(3 * H, dtype=dtype),  # MP: zeros, (3H,)
        }

    def forward(self, x, state=None, copy=True):
        """x (B, n_in), state h (B, H) or None (zeros) -> (h', h', cache).

        The output and the new state are the same array h' (B, H).
        """
        p = self.params
        H = self.n_hidden
        if copy:  # the cache must not alias a caller's buffer; a fresh x may skip it
            x = np.array(x, dtype=self.dtype)  # (B, n_in)
        if state is None:  # a call from rest, h = 0: W_h* h = 0, so gh is b_h* alone
            h = np.zeros((x.shape[0], H), dtype=self.dtype)  # (B, H)
            gh = np.zeros((x.shape[0], 3 * H), dtype=self.dtype)  # (B, 3H)
            gh += p["bias_hh"]
        else:
            h = np.array(state, dtype=self.dtype)  # (B, H)
            gh = np.dot(h, p["weight_hh"].T)  # (B, 3H)   W_h* h, then b_h* in place
            gh += p["bias_hh"]
        gi = np.dot(x, p["weight_ih"].T)  # (B, 3H)   W_i* x, then b_i* in place
        gi += p["bias_ih"]
        r = _sigmoid(gi[:, :H] + gh[:, :H], True)  # (B, H)   (G1)
        z = _sigmoid(gi[:, H : 2 * H] + gh[:, H : 2 * H], True)  # (B, H)   (G2)
        hn = gh[:, 2 * H :]  # (B, H)   W_hn h + b_hn
        a_n = r * hn  # (B, H)   (G3): r * (W_hn h + b_hn), then W_in x + b_in in place
        a_n += gi[:, 2 * H :]
        n = np.tanh(a_n)  # (B, H)   (G3)
        h_new = 1.0 - z  # (B, H)   (G4), then times n in place
        h_new *= n
        if state is not None:  # from rest h = 0, and z * h would add zeros
            h_new += z * h
        return h_new, h_new, (x, h, r, z, n, hn)

    def backward(self, dy, dstate, cache, need_grads=True):
        """dy, dstate: dLoss/dh' (B, H) from the output and from the state, each
        may be None -> (dx (B, n_in), dh (B, H), grads); grads is None unless
        ``need_grads``."""
        x, h, r, z, n, hn = cache
        p = self.params
        H = self.n_hidden
        dh_new = np.zeros(h.shape, dtype=self.dtype)  # (B, H)   dLoss/dh'
        if dy is not None:
            dh_new += dy  # y is h'
        if dstate is not None:
            dh_new += dstate
        dn = dh_new * (1.0 - z)  # (B, H)   from (G4)
        dz = dh_new * (h - n)  # (B, H)   from (G4)
        dh = dh_new * z  # (B, H)   from (G4), direct path z * h
        da_n = dn * (1.0 - n * n)  # (B, H)   from (G3), through tanh
        da_r = da_n * hn * (r * (1.0 - r))  # (B, H)   from (G3) then (G1), through sigma
        da_z = dz * (z * (1.0 - z))  # (B, H)   from (G2), through sigma
        dgi = np.zeros((x.shape[0], 3 * H), dtype=self.dtype)  # (B, 3H)   dLoss/d(gi)
        dgi[:, :H] = da_r
        dgi[:, H : 2 * H] = da_z
        dgi[:, 2 * H :] = da_n
        dgh = np.zeros((x.shape[0], 3 * H), dtype=self.dtype)  # (B, 3H)   dLoss/d(gh)
        dgh[:, :H] = da_r
        dgh[:, H : 2 * H] = da_z
        dgh[:, 2 * H :] = da_n * r  # from (G3): gh's n-slice is multiplied by r
        grads = None
        if need_grads:
            grads = {
                "weight_ih": np.dot(dgi.T, x),  # (3H, n_in)
                "weight_hh": np.dot(dgh.T, h),  # (3H, H)
                "bias_ih": np.sum(dgi, axis=0),  # (3H,)
                "bias_hh": np.sum(dgh, axis=0),  # (3H,)
            }
        dx = np.dot(dgi, p["weight_ih"])  # (B, n_in)
        dh += np.dot(dgh, p["weight_hh"])  # (B, H)   paths through (G1)-(G3)
        return dx, dh, grads


class LSTM:
    """Long short-term memory cell, one time step (PyTorch ``torch.nn.LSTM`` equations).

    Notation
    - B: batch size; n_in: input size; H: hidden size (``n_hidden``)
    - x (B, n_in): input; (h, c) (B, H) each: previous hidden and cell state;
      (h', c'): new state; the output y is h'
    - i, f, g, o (B, H): input gate, forget gate, cell candidate, output gate
    - W_ih = params["weight_ih"] (4H, n_in) = [W_ii; W_if; W_ig; W_io] (gate order i, f, g, o)
    - W_hh = params["weight_hh"] (4H, H) = [W_hi; W_hf; W_hg; W_ho]
    - b_ih = params["bias_ih"] (4H,), b_hh = params["bias_hh"] (4H,), same order
    - a (B, 4H) = W_ih x + b_ih + W_hh h + b_hh = [a_i, a_f, a_g, a_o]: pre-activations
    - sigma: logistic sigmoid; *: elementwise product

    Equations
        (L1)  i  = sigma(a_i)
        (L2)  f  = sigma(a_f)
        (L3)  g  = tanh(a_g)
        (L4)  o  = sigma(a_o)
        (L5)  c' = f * c + i * g
        (L6)  h' = o * tanh(c')
    """

    kind = "lstm"

    def __init__(self, n_in, n_hidden, dtype=FLOAT):  # MP: no rng
        # MP: no random initialisation on the board: load_model fills the params
        self.n_in = n_in
        self.n_hidden = n_hidden
        self.n_out = n_hidden  # the output is the new hidden state h'
        self.dtype = dtype
        H = n_hidden
        # MP: (no initialisation bound)
        self.params = {
            "weight_ih": np.zeros((4 * H, n_in), dtype=dtype),  # MP: zeros, (4H, n_in)
            "weight_hh": np.zeros((4 * H, H), dtype=dtype),  # MP: zeros, (4H, H)
            "bias_ih": np.zeros(4 * H, dtype=dtype),  # MP: zeros, (4H,)
            "bias_hh": np.zeros(4 * H, dtype=dtype),  # MP: zeros, (4H,)
        }
        # MP: (the forget-gate bias of 1 is a training initialisation)

    def forward(self, x, state=None, copy=True):
        """x (B, n_in), state (h, c) of (B, H) or None (zeros) -> (h', (h', c'), cache)."""
        p = self.params
        H = self.n_hidden
        if copy:  # the cache must not alias a caller's buffer; a fresh x may skip it
            x = np.array(x, dtype=self.dtype)  # (B, n_in)
        a = np.dot(x, p["weight_ih"].T)  # (B, 4H)
        a += p["bias_ih"]
        if state is None:  # a call from rest, h = c = 0: W_hh h = 0, so only b_hh is added
            h = np.zeros((x.shape[0], H), dtype=self.dtype)  # (B, H)
            c = np.zeros((x.shape[0], H), dtype=self.dtype)  # (B, H)
            a += p["bias_hh"]  # (B, 4H)
        else:
            h = np.array(state[0], dtype=self.dtype)  # (B, H)
            c = np.array(state[1], dtype=self.dtype)  # (B, H)
            a += np.dot(h, p["weight_hh"].T) + p["bias_hh"]  # (B, 4H)
        i = _sigmoid(a[:, :H], True)  # (B, H)   (L1); a's slices are spent
        f = _sigmoid(a[:, H : 2 * H], True)  # (B, H)   (L2)
        g = np.tanh(a[:, 2 * H : 3 * H])  # (B, H)   (L3)
        o = _sigmoid(a[:, 3 * H :], True)  # (B, H)   (L4)
        if state is None:  # from rest c = 0, and f * c would add zeros
            c_new = i * g  # (B, H)   (L5)
        else:
            c_new = f * c  # (B, H)   (L5)
            c_new += i * g
        tc = np.tanh(c_new)  # (B, H)   tanh(c') in (L6)
        h_new = o * tc  # (B, H)   (L6)
        return h_new, (h_new, c_new), (x, h, c, i, f, g, o, tc)

    def backward(self, dy, dstate, cache, need_grads=True):
        """dy: dLoss/dh' (B, H) or None; dstate: (dh', dc') of (B, H), None, or with
        None entries -> (dx (B, n_in), (dh, dc) (B, H) each, grads); grads is None
        unless ``need_grads``."""
        x, h, c, i, f, g, o, tc = cache
        p = self.params
        H = self.n_hidden
        dh_new = np.zeros(h.shape, dtype=self.dtype)  # (B, H)   dLoss/dh'
        dc_new = np.zeros(h.shape, dtype=self.dtype)  # (B, H)   dLoss/dc'
        if dy is not None:
            dh_new += dy  # y is h'
        if dstate is not None:
            if dstate[0] is not None:
                dh_new += dstate[0]
            if dstate[1] is not None:
                dc_new += dstate[1]
        do = dh_new * tc  # (B, H)   from (L6)
        dc_new += dh_new * o * (1.0 - tc * tc)  # (B, H)   from (L6), through tanh(c')
        di = dc_new * g  # (B, H)   from (L5)
        df = dc_new * c  # (B, H)   from (L5)
        dg = dc_new * i  # (B, H)   from (L5)
        dc = dc_new * f  # (B, H)   from (L5)
        da = np.zeros((x.shape[0], 4 * H), dtype=self.dtype)  # (B, 4H)   dLoss/da
        da[:, :H] = di * (i * (1.0 - i))  # from (L1)
        da[:, H : 2 * H] = df * (f * (1.0 - f))  # from (L2)
        da[:, 2 * H : 3 * H] = dg * (1.0 - g * g)  # from (L3)
        da[:, 3 * H :] = do * (o * (1.0 - o))  # from (L4)
        grads = None
        if need_grads:
            db = np.sum(da, axis=0)  # (4H,)   a holds b_ih + b_hh, so both get db
            grads = {
                "weight_ih": np.dot(da.T, x),  # (4H, n_in)
                "weight_hh": np.dot(da.T, h),  # (4H, H)
                "bias_ih": db,
                "bias_hh": db.copy(),
            }
        dx = np.dot(da, p["weight_ih"])  # (B, n_in)
        dh = np.dot(da, p["weight_hh"])  # (B, H)
        return dx, (dh, dc), grads


def n_params(layer):
    """Total number of weights and biases of ``layer``."""
    total = 0
    for value in layer.params.values():
        total += value.size
    return int(total)


_LAYERS = {"dense": Dense, "gru": GRU, "lstm": LSTM}


def make_layer(kind, **kwargs):
    """Build a layer by its ``kind`` ("dense", "gru" or "lstm"); kwargs go to its constructor."""
    if kind not in _LAYERS:
        raise ValueError(f"kind must be one of {tuple(_LAYERS)}, got {kind!r}")
    return _LAYERS[kind](**kwargs)
