"""A pure-Python array backend for MicroPython firmware without ulab.

It implements the part of numpy's (and ulab's) interface that the port uses, and
nothing else: float arrays of one or two dimensions, stored row-major in a flat
list; elementwise arithmetic with numpy's broadcasting (same shape, a scalar, or a row
(n,) against (B, n)); comparisons; slicing with integers and slices, which returns
copies (numpy and ulab return views: the port never writes through a view, so the
results are the same); ``dot``; reductions with ``axis``. Results equal numpy's to
round-off (sums are taken in a different order).

It is slow, about 1 us per multiply-add under MicroPython on a PC, so a control step
takes tenths of a second on a board: a ulab firmware is the fast path (docs/esp32.md).
Hence the hot paths are written for MicroPython's interpreter, as measured under it:
elementwise loops index their lists (a comprehension over ``zip`` builds a tuple per
element, 2.5 times slower), a float operand is used as it is (not a list of copies,
3.5 times faster), one element is read or written without the general index path.
"""

import math

float64 = "float64"  # the only dtype: Python floats (double here, single on most boards)
inf = float("inf")
_builtin_max = max  # this module defines numpy's max, sum, abs, all and any below


class _Slicer:
    def __getitem__(self, key):
        return key


_ALL = _Slicer()[:]  # slice(None, None, None); MicroPython cannot call slice() itself


def _shape_of(obj):
    if isinstance(obj, ndarray):
        return obj.shape
    if isinstance(obj, (list, tuple)):
        if len(obj) == 0:
            return (0,)
        inner = _shape_of(obj[0])
        for item in obj:
            if _shape_of(item) != inner:
                raise ValueError("setting an array element with a sequence: ragged lists")
        return (len(obj),) + inner
    return ()


def _flatten(obj, out):
    if isinstance(obj, ndarray):
        out.extend(obj.data)
    elif isinstance(obj, (list, tuple)):
        for item in obj:
            _flatten(item, out)
    else:
        out.append(float(obj))
    return out


def _size(shape):
    n = 1
    for s in shape:
        n *= s
    return n


class ndarray:
    """A float array of at most two dimensions: ``data`` (flat list), ``shape``.

    No ``__float__``: MicroPython would call it for ``2.0 * a`` instead of ``a.__rmul__``.
    """

    def __init__(self, data, shape):
        self.data = data
        self.shape = shape

    dtype = float64

    @property
    def ndim(self):
        return len(self.shape)

    @property
    def size(self):
        return len(self.data)

    @property
    def T(self):
        if len(self.shape) < 2:
            return self.copy()
        r, c = self.shape
        d = self.data
        return ndarray([d[i * c + j] for j in range(c) for i in range(r)], (c, r))

    def copy(self):
        return ndarray(list(self.data), self.shape)

    def reshape(self, shape):
        if isinstance(shape, int):
            shape = (shape,)
        shape = tuple(shape)
        if _size(shape) != len(self.data):
            raise ValueError("cannot reshape array of size %d into shape %r"
                             % (len(self.data), shape))
        return ndarray(list(self.data), shape)

    def tolist(self):
        if len(self.shape) < 2:
            return list(self.data)
        c = self.shape[1]
        return [self.data[i * c:(i + 1) * c] for i in range(self.shape[0])]

    def __len__(self):
        return self.shape[0]

    def __iter__(self):
        if len(self.shape) < 2:
            return iter(self.data)
        return iter([self[i] for i in range(self.shape[0])])

    def __repr__(self):
        return "array(%r)" % (self.tolist(),)

    # ------------------------------------------------------------- indexing
    def _index(self, key):
        """(row indices, column indices, result shape) for ``key``; columns None for 1-D."""
        if len(self.shape) == 1:
            if isinstance(key, tuple):
                if len(key) != 1:
                    raise IndexError("too many indices for a 1-D array")
                key = key[0]
            rows, squeeze = _axis(key, self.shape[0])
            return rows, None, (() if squeeze else (len(rows),))
        if not isinstance(key, tuple):
            key = (key, _ALL)
        if len(key) != 2:
            raise IndexError("too many indices for a 2-D array")
        rows, sq_r = _axis(key[0], self.shape[0])
        cols, sq_c = _axis(key[1], self.shape[1])
        shape = (() if sq_r else (len(rows),)) + (() if sq_c else (len(cols),))
        return rows, cols, shape

    def _element(self, key):
        """The flat index of the one element ``key`` names (an int in range on a 1-D
        array, two on a 2-D one), else -1: the solver's scalar loops skip ``_index``."""
        if type(key) is int:
            if len(self.shape) == 1 and 0 <= key < self.shape[0]:
                return key
        elif type(key) is tuple and len(key) == 2 and len(self.shape) == 2:
            i, j = key
            r, c = self.shape
            if type(i) is int and type(j) is int and 0 <= i < r and 0 <= j < c:
                return i * c + j
        return -1

    def __getitem__(self, key):
        k = self._element(key)
        if k >= 0:
            return self.data[k]
        rows, cols, shape = self._index(key)
        d = self.data
        if cols is None:
            values = [d[i] for i in rows]
        elif _contiguous(cols):  # a block of columns: slice each row of the flat list
            c, j0, j1 = self.shape[1], cols[0], cols[-1] + 1
            values = []
            for i in rows:
                values.extend(d[i * c + j0:i * c + j1])
        else:
            c = self.shape[1]
            values = [d[i * c + j] for i in rows for j in cols]
        if shape == ():
            return values[0]
        return ndarray(values, shape)

    def __setitem__(self, key, value):
        if type(value) is float:  # a scalar into one element
            k = self._element(key)
            if k >= 0:
                self.data[k] = value
                return
        rows, cols, shape = self._index(key)
        values = _broadcast_to(value, shape)
        d = self.data
        if cols is None:
            for q, i in enumerate(rows):
                d[i] = values[q]
            return
        if _contiguous(cols):  # a block of columns: assign each row's slice
            c, j0, w = self.shape[1], cols[0], len(cols)
            for q, i in enumerate(rows):
                d[i * c + j0:i * c + j0 + w] = values[q * w:(q + 1) * w]
            return
        c, q = self.shape[1], 0
        for i in rows:
            for j in cols:
                d[i * c + j] = values[q]
                q += 1

    # ------------------------------------------------------------- arithmetic
    def __add__(self, other):
        if type(other) is float:
            return ndarray([x + other for x in self.data], self.shape)
        a, b, shape = _pair(self, other)
        return ndarray([a[i] + b[i] for i in range(len(a))], shape)

    def __radd__(self, other):
        return self.__add__(other)

    def __sub__(self, other):
        if type(other) is float:
            return ndarray([x - other for x in self.data], self.shape)
        a, b, shape = _pair(self, other)
        return ndarray([a[i] - b[i] for i in range(len(a))], shape)

    def __rsub__(self, other):
        if type(other) is float:
            return ndarray([other - x for x in self.data], self.shape)
        a, b, shape = _pair(self, other)
        return ndarray([b[i] - a[i] for i in range(len(a))], shape)

    def __mul__(self, other):
        if type(other) is float:
            return ndarray([x * other for x in self.data], self.shape)
        a, b, shape = _pair(self, other)
        return ndarray([a[i] * b[i] for i in range(len(a))], shape)

    def __rmul__(self, other):
        return self.__mul__(other)

    def __truediv__(self, other):
        if type(other) is float and other != 0.0:
            return ndarray([x / other for x in self.data], self.shape)
        a, b, shape = _pair(self, other)
        return ndarray([a[i] / b[i] if b[i] != 0.0 else _div(a[i], b[i])
                        for i in range(len(a))], shape)

    def __rtruediv__(self, other):
        a, b, shape = _pair(self, other)
        return ndarray([b[i] / a[i] if a[i] != 0.0 else _div(b[i], a[i])
                        for i in range(len(a))], shape)

    def __neg__(self):
        return ndarray([-x for x in self.data], self.shape)

    def __iadd__(self, other):
        result = self.__add__(other)
        self._assign(result)
        return self

    def __isub__(self, other):
        result = self.__sub__(other)
        self._assign(result)
        return self

    def __imul__(self, other):
        result = self.__mul__(other)
        self._assign(result)
        return self

    def __itruediv__(self, other):
        result = self.__truediv__(other)
        self._assign(result)
        return self

    def _assign(self, result):
        if result.shape != self.shape:
            raise ValueError("in-place result shape %r differs from %r"
                             % (result.shape, self.shape))
        self.data[:] = result.data

    # ------------------------------------------------------------- comparisons
    def __lt__(self, other):
        a, b, shape = _pair(self, other)
        return ndarray([x < y for x, y in zip(a, b)], shape)

    def __le__(self, other):
        a, b, shape = _pair(self, other)
        return ndarray([x <= y for x, y in zip(a, b)], shape)

    def __gt__(self, other):
        a, b, shape = _pair(self, other)
        return ndarray([x > y for x, y in zip(a, b)], shape)

    def __ge__(self, other):
        a, b, shape = _pair(self, other)
        return ndarray([x >= y for x, y in zip(a, b)], shape)

    def __ne__(self, other):
        a, b, shape = _pair(self, other)
        return ndarray([x != y for x, y in zip(a, b)], shape)


def _div(x, y):
    """x / y with IEEE results for y = 0 (numpy's), not ZeroDivisionError."""
    if y == 0.0:
        if x == 0.0 or x != x:
            return math.nan
        return math.copysign(inf, x) * math.copysign(1.0, y)
    return x / y


def _axis(key, n):
    """Indices selected along an axis of length n, and whether the axis is dropped."""
    if isinstance(key, slice):
        start, stop, step = key.start, key.stop, key.step
        return list(range(n))[start:stop:step], False
    i = int(key)
    if i < 0:
        i += n
    if not 0 <= i < n:
        raise IndexError("index %d is out of bounds for axis with size %d" % (key, n))
    return [i], True


def _contiguous(indices):
    """Whether ``indices`` (from ``_axis``: a range's) increase by one, more than one of
    them (one column is quicker element by element)."""
    return len(indices) > 1 and indices[-1] - indices[0] + 1 == len(indices)


def _as2d(shape):
    if len(shape) == 2:
        return shape
    if len(shape) == 1:
        return (1, shape[0])
    return (1, 1)


def _expand(data, shape, out_shape):
    """``data`` of ``shape`` broadcast to ``out_shape`` (numpy's rules, at most 2-D)."""
    if shape == out_shape:
        return data
    r0, c0 = _as2d(shape)
    R, C = _as2d(out_shape)
    if r0 == 1 and c0 == 1:
        return [data[0]] * (R * C)
    if r0 == 1:
        return data * R  # one row repeated
    if c0 == 1:
        out = []
        for x in data:
            out.extend([x] * C)
        return out
    raise ValueError("operands could not be broadcast together with shapes %r %r"
                     % (shape, out_shape))


def _broadcast_shape(s1, s2):
    if s1 == s2:
        return s1
    n = _builtin_max(len(s1), len(s2))
    a = (1,) * (n - len(s1)) + s1
    b = (1,) * (n - len(s2)) + s2
    out = []
    for x, y in zip(a, b):
        if x != y and x != 1 and y != 1:
            raise ValueError("operands could not be broadcast together with shapes %r %r"
                             % (s1, s2))
        out.append(_builtin_max(x, y))
    return tuple(out)


def _pair(a, b):
    """Flat lists of a and b broadcast to one shape, and that shape."""
    if not isinstance(b, ndarray):
        b = float(b)
        return a.data, [b] * len(a.data), a.shape
    if a.shape == b.shape:
        return a.data, b.data, a.shape
    shape = _broadcast_shape(a.shape, b.shape)
    return _expand(a.data, a.shape, shape), _expand(b.data, b.shape, shape), shape


def _broadcast_to(value, shape):
    if isinstance(value, ndarray):
        if value.shape == shape:
            return value.data
        if _broadcast_shape(value.shape, shape) != shape:
            raise ValueError("could not broadcast %r into shape %r" % (value.shape, shape))
        return _expand(value.data, value.shape, shape)
    if isinstance(value, (list, tuple)):
        return _broadcast_to(array(value), shape)
    return [float(value)] * _size(shape)


# ----------------------------------------------------------------- construction
def array(obj, dtype=float64):
    """A new array from a number, a (nested) list or tuple, or an array (copied)."""
    shape = _shape_of(obj)
    if len(shape) > 2:
        raise ValueError("at most 2-D arrays")
    return ndarray(_flatten(obj, []), shape)


def zeros(shape, dtype=float64):
    if isinstance(shape, int):
        shape = (shape,)
    return ndarray([0.0] * _size(shape), tuple(shape))


def ones(shape, dtype=float64):
    if isinstance(shape, int):
        shape = (shape,)
    return ndarray([1.0] * _size(shape), tuple(shape))


def eye(n, dtype=float64):
    out = zeros((n, n))
    for i in range(n):
        out.data[i * n + i] = 1.0
    return out


def diag(v):
    """The (n, n) matrix with the 1-D v on its diagonal, or the diagonal of a 2-D v."""
    if len(v.shape) == 1:
        n = v.shape[0]
        out = zeros((n, n))
        for i in range(n):
            out.data[i * n + i] = v.data[i]
        return out
    r, c = v.shape
    return ndarray([v.data[i * c + i] for i in range(min(r, c))], (min(r, c),))


def concatenate(arrays, axis=0):
    """Join 1-D arrays, or 2-D arrays along their rows (axis 0)."""
    if axis != 0:
        raise ValueError("only axis=0 is supported")
    data, rows, tail = [], 0, None
    for a in arrays:
        data.extend(a.data)
        rows += a.shape[0]
        if tail is None:
            tail = a.shape[1:]
        elif a.shape[1:] != tail:
            raise ValueError("all the input array dimensions except axis 0 must match")
    return ndarray(data, (rows,) + tail)


# ----------------------------------------------------------------- linear algebra
def dot(a, b):
    """Matrix products of 1-D and 2-D arrays, as numpy.dot."""
    if len(a.shape) == 1 and len(b.shape) == 1:
        if a.shape != b.shape:
            raise ValueError("shapes %r and %r not aligned" % (a.shape, b.shape))
        acc, x, y = 0.0, a.data, b.data
        for k in range(len(x)):
            acc += x[k] * y[k]
        return acc
    ar, ac = (1, a.shape[0]) if len(a.shape) == 1 else a.shape
    br, bc = (b.shape[0], 1) if len(b.shape) == 1 else b.shape
    if ac != br:
        raise ValueError("shapes %r and %r not aligned" % (a.shape, b.shape))
    A, B = a.data, b.data
    cols = [B[j::bc] for j in range(bc)]  # B's columns: the inner loop runs along lists
    out = []
    for i in range(ar):
        row = A[i * ac:(i + 1) * ac]
        nonzero = [k for k in range(ac) if row[k] != 0.0]  # selection matrices: mostly 0
        for col in cols:
            acc = 0.0  # sum over k of A[i, k] B[k, j], in the order of k
            for k in nonzero:
                acc += row[k] * col[k]
            out.append(acc)
    if len(a.shape) == 1:
        shape = (bc,)
    elif len(b.shape) == 1:
        shape = (ar,)
    else:
        shape = (ar, bc)
    return ndarray(out, shape)


# ----------------------------------------------------------------- elementwise
def _map(f, a):
    if isinstance(a, ndarray):
        return ndarray([f(x) for x in a.data], a.shape)
    return f(a)


def tanh(a):
    return _map(math.tanh, a)


def sqrt(a):
    return _map(math.sqrt, a)


def exp(a):
    return _map(math.exp, a)


def abs(a):  # noqa: A001 - numpy's name
    return _map(_abs, a)


def _abs(x):
    return x if x >= 0.0 else -x


def isfinite(a):
    return _map(_isfinite, a)


def _isfinite(x):
    return x - x == 0.0  # False for inf (inf - inf = nan) and nan


def maximum(a, b):
    x, y, shape = _pair(array(a) if not isinstance(a, ndarray) else a, b)
    return ndarray([p if p >= q or p != p else q for p, q in zip(x, y)], shape)


def minimum(a, b):
    x, y, shape = _pair(array(a) if not isinstance(a, ndarray) else a, b)
    return ndarray([p if p <= q or p != p else q for p, q in zip(x, y)], shape)


# ----------------------------------------------------------------- reductions
def _reduce(f, a, axis):
    if axis is None or len(a.shape) == 1:
        return f(a.data)
    r, c = a.shape
    d = a.data
    if axis == 0:
        return ndarray([f(d[j::c]) for j in range(c)], (c,))
    return ndarray([f(d[i * c:(i + 1) * c]) for i in range(r)], (r,))


def _sum(values):
    acc = 0.0
    for x in values:
        acc += x
    return acc


def _max(values):
    best = values[0]
    for x in values:
        if x > best or x != x:
            best = x
    return best


def _all(values):
    for x in values:
        if not x:
            return False
    return True


def _any(values):
    for x in values:
        if x:
            return True
    return False


def sum(a, axis=None):  # noqa: A001 - numpy's name
    return _reduce(_sum, a, axis)


def max(a, axis=None):  # noqa: A001 - numpy's name
    return _reduce(_max, a, axis)


def all(a, axis=None):  # noqa: A001 - numpy's name
    return _reduce(_all, a, axis)


def any(a, axis=None):  # noqa: A001 - numpy's name
    return _reduce(_any, a, axis)
