"""The mirror contract: micropython/nlsoft/X.py follows nlsoft_min/X.py line for line.

For every mirrored module: the port's functions (methods as Class.name) appear in
nlsoft_min's module in the same order; their bodies are the same lines except where
the port's lines carry a ``# MP:`` comment (a difference may replace or drop lines of
nlsoft_min, never silently); their arguments are the same unless the port's ``def``
line says ``# MP:``; ALL_CAPS constants they share are the same source. Every other
function of a mirrored nlsoft_min module is listed in HOST_ONLY with its reason, so a
new board-path function cannot be forgotten. And the port uses only what ulab offers.
"""

import ast
import difflib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
HOST, PORT = ROOT / "nlsoft_min", ROOT / "micropython" / "nlsoft"
MIRRORED = ("errors", "layers", "model", "predictor", "derivatives", "cost", "solver",
            "controller", "dynamixel", "link")
PORT_ONLY_MODULES = {"__init__", "backend", "purenp"}  # the array backend
HOST_ONLY_MODULES = {  # nlsoft_min modules with no port: none of them runs on the board
    "__init__": "the package's docstring and version",
    "__main__": "python -m nlsoft_min, the command line",
    "cli": "the command line",
    "data": "Step 1 logs and datasets, for training",
    "excitation": "Step 1 excitation sequences, for logging training data",
    "train": "Step 2, the backprop trainer",
    "plant": "the simulated twin",
    "trajectories": "the host makes the path; deploy writes its points to path.f32, "
                    "which the board's main.ReferencePath reads",
    "experiments": "track, table, disturb and bench on the twin",
    "figures": "matplotlib plots",
    "files": "the repository's paths and safe writes on the host",
    "footprint": "measures the port from the host",
    "golden": "records and replays episodes from the host",
    "mpvm": "runs the MicroPython WebAssembly build under Node.js",
    "hil": "the host's side of hardware in the loop: the twin, over the link",
    "deploy": "copies files onto the board with mpremote",
}
HOST_ONLY = {  # nlsoft_min functions that never run on the board, and why
    "layers": {"_uniform": "random initialisation (training)"},
    "model": {
        "RecursiveModel.initial_state": "carry_state models, which the controller rejects",
        "RecursiveModel.predict": "host convenience (np.atleast_2d)",
        "RecursiveModel.param_arrays": "training",
        "RecursiveModel.astype": "the host's float32 copy",
        "model_to_dict": "writing weights (training)",
        "save_model": "writing weights (training)",
        "reject_constant": "CPython's json accepts NaN; MicroPython's rejects it itself",
        "fit_normalisation": "training",
        "describe": "host report",
    },
}
# What ulab.numpy 6 offers and the port uses (ulab's documentation: numpy-functions,
# numpy-universal, ulab-ndarray); purenp implements the same names.
ULAB_NAMES = {"array", "zeros", "ones", "eye", "diag", "dot", "tanh", "sqrt", "abs",
              "maximum", "minimum", "sum", "max", "all", "any", "isfinite", "concatenate",
              "ndarray"}


def functions(path):
    """[(qualified name, node)] of top-level functions and class methods, in order."""
    tree = ast.parse(path.read_text())
    out = []
    for node in tree.body:
        if isinstance(node, ast.FunctionDef):
            out.append((node.name, node))
        elif isinstance(node, ast.ClassDef):
            out.extend((f"{node.name}.{sub.name}", sub) for sub in node.body
                       if isinstance(sub, ast.FunctionDef))
    return out


def constants(path):
    tree = ast.parse(path.read_text())
    text = path.read_text()
    out = {}
    for node in tree.body:
        if isinstance(node, ast.Assign) and all(isinstance(t, ast.Name) for t in node.targets):
            for target in node.targets:
                if target.id.isupper():
                    out[target.id] = ast.get_source_segment(text, node)
    return out


def header_and_body(path, node):
    """The def line(s) up to the signature's colon, and the rest of the function: its
    statements and comments, including comments right after its last statement."""
    lines = path.read_text().splitlines()
    end, depth = node.lineno - 1, 0
    while True:  # the signature ends at the line where its brackets close on a ':'
        code = lines[end].split("#")[0].rstrip()
        depth += sum(code.count(c) for c in "([{") - sum(code.count(c) for c in ")]}")
        if depth == 0 and code.endswith(":"):
            break
        end += 1
    def_line = lines[node.lineno - 1]
    last, indent = node.end_lineno, len(def_line) - len(def_line.lstrip())
    while (last < len(lines) and lines[last].lstrip().startswith("#")
           and len(lines[last]) - len(lines[last].lstrip()) > indent):
        last += 1
    return lines[node.lineno - 1:end + 1], [ln.rstrip() for ln in lines[end + 1:last]]


def body_differences(host_body, port_body):
    """Blocks where the bodies differ and the port does not say ``# MP:`` on every line."""
    bad = []
    matcher = difflib.SequenceMatcher(a=host_body, b=port_body, autojunk=False)
    for tag, i1, i2, j1, j2 in matcher.get_opcodes():
        if tag == "equal":
            continue
        port_lines = port_body[j1:j2]
        if not port_lines or not all("# MP:" in ln for ln in port_lines):
            bad.append((host_body[i1:i2], port_lines))
    return bad


def test_the_port_has_exactly_the_mirrored_modules():
    port = {p.stem for p in PORT.glob("*.py")}
    assert port - PORT_ONLY_MODULES == set(MIRRORED)
    assert all((HOST / f"{m}.py").is_file() for m in MIRRORED)


def test_every_other_module_is_host_only_with_its_reason():
    """A new nlsoft_min module is either mirrored or says why the board never runs it."""
    host = {p.stem for p in HOST.glob("*.py")}
    assert host - set(MIRRORED) == set(HOST_ONLY_MODULES)
    assert not set(MIRRORED) & set(HOST_ONLY_MODULES)


@pytest.mark.parametrize("module", MIRRORED)
def test_functions_in_the_same_order_and_none_forgotten(module):
    host = [name for name, _ in functions(HOST / f"{module}.py")]
    port = [name for name, node in functions(PORT / f"{module}.py")
            if "# MP:" not in header_and_body(PORT / f"{module}.py", node)[0][0]
            or name in host]
    missing = [name for name in port if name not in host]
    assert not missing, f"port functions with no nlsoft_min original: {missing}"
    assert [name for name in host if name in port] == port, "order differs"
    host_only = HOST_ONLY.get(module, {})
    forgotten = [name for name in host if name not in port and name not in host_only]
    assert not forgotten, f"nlsoft_min functions neither ported nor HOST_ONLY: {forgotten}"
    stale = [name for name in host_only if name not in host]
    assert not stale, f"HOST_ONLY names no longer in nlsoft_min: {stale}"


@pytest.mark.parametrize("module", MIRRORED)
def test_bodies_match_up_to_mp_lines(module):
    host = dict(functions(HOST / f"{module}.py"))
    failures = []
    for name, node in functions(PORT / f"{module}.py"):
        if name not in host:
            continue
        p_head, p_body = header_and_body(PORT / f"{module}.py", node)
        h_head, h_body = header_and_body(HOST / f"{module}.py", host[name])
        if not any("# MP:" in ln for ln in p_head):
            assert [a.arg for a in node.args.args] == [a.arg for a in host[name].args.args], \
                f"{module}.{name}: arguments differ and the def line has no # MP:"
        for h, p in body_differences(h_body, p_body):
            failures.append(f"{module}.{name}:\n  nlsoft_min: {h}\n  port:       {p}")
    assert not failures, "\n".join(failures)


@pytest.mark.parametrize("module", MIRRORED)
def test_shared_constants_are_the_same(module):
    host, port = constants(HOST / f"{module}.py"), constants(PORT / f"{module}.py")
    differ = [k for k in set(host) & set(port) if host[k] != port[k] and "# MP:" not in port[k]]
    assert not differ, differ


def test_body_rule_catches_an_unmarked_change():
    assert body_differences(["a = 1", "b = 2"], ["a = 1", "b = 3"])
    assert body_differences(["a = 1", "b = 2"], ["a = 1"])  # a silent deletion
    assert not body_differences(["a = 1", "b = 2"], ["a = 1", "b = 3  # MP: why"])
    assert not body_differences(["a = 1", "b = 2"], ["a = 1", "# MP: b is not needed"])


def np_names_and_forbidden(path):
    """np.<name> attributes used, and uses of what ulab lacks (@, None indexing)."""
    tree = ast.parse(path.read_text())
    names, bad = set(), []
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                and node.value.id == "np"):
            names.add(node.attr)
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.MatMult):
            bad.append(f"line {node.lineno}: @")
        if isinstance(node, ast.Subscript):
            parts = node.slice.elts if isinstance(node.slice, ast.Tuple) else [node.slice]
            if any(isinstance(p, ast.Constant) and p.value is None for p in parts):
                bad.append(f"line {node.lineno}: None (newaxis) index")
    return names, bad


@pytest.mark.parametrize("module", MIRRORED)
def test_the_port_uses_only_what_ulab_offers(module):
    names, bad = np_names_and_forbidden(PORT / f"{module}.py")
    assert not bad, bad
    assert names <= ULAB_NAMES, sorted(names - ULAB_NAMES)
    assert "import numpy" not in (PORT / f"{module}.py").read_text()  # only via backend


def test_purenp_implements_every_name_the_port_uses():
    text = (PORT / "purenp.py").read_text()
    missing = [n for n in ULAB_NAMES if f"\ndef {n}(" not in text and f"\nclass {n}:" not in text]
    assert not missing, missing
