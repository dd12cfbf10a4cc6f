"""The envserver never evaluates what a client sends.

An audit of its own code, as a test so that it stays true: no eval/exec/compile/__import__,
no literal_eval, no deserialiser that runs code (pickle, marshal, shelve, yaml, …), and
importlib only where the operator (not a client) names the module. The wire-level payload
tests (code and pickles in Make, directly and through the proxy) are in
crates/rewire-proxy/tests/security.rs.
"""

from __future__ import annotations

import ast
from pathlib import Path

import rewire_envserver
from rewire_envserver.proto import env_pb2 as pb
from rewire_envserver.session import kwargs_from_proto

PACKAGE = Path(rewire_envserver.__file__).resolve().parent
CODE_RUNNING_CALLS = {"eval", "exec", "compile", "__import__", "literal_eval", "execfile"}
CODE_RUNNING_MODULES = {
    "pickle", "_pickle", "cPickle", "cloudpickle", "dill", "jsonpickle", "marshal", "shelve",
    "yaml", "code", "codeop", "runpy",
}
# importlib.import_module with names the operator gives (--import) or fixed ones (the
# generated proto modules); never a client's.
IMPORTLIB_ALLOWED = {"__main__.py", "proto.py"}


def _findings(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        where = f"{path.name}:{getattr(node, 'lineno', '?')}"
        if isinstance(node, ast.Import):
            names = [a.name.split(".")[0] for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = [(node.module or "").split(".")[0]]
        else:
            names = []
        found += [f"{where}: imports {n}" for n in names if n in CODE_RUNNING_MODULES]
        if isinstance(node, ast.Call):
            func = node.func
            name = func.id if isinstance(func, ast.Name) else getattr(func, "attr", None)
            if name in CODE_RUNNING_CALLS:
                found.append(f"{where}: calls {name}")
            if name == "import_module" and path.name not in IMPORTLIB_ALLOWED:
                found.append(f"{where}: importlib.import_module")
    return found


def test_the_envserver_code_runs_nothing_it_is_sent():
    files = sorted(PACKAGE.rglob("*.py"))
    assert len(files) >= 5, files
    findings = [f for path in files for f in _findings(path)]
    assert findings == [], "\n".join(findings)


def test_the_audit_finds_what_it_looks_for(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text(
        "import pickle\nfrom yaml import load\nimport importlib\n"
        "eval(x)\nexec(x)\nast.literal_eval(x)\nimportlib.import_module(x)\n"
    )
    assert len(_findings(bad)) == 6


def test_text_kwargs_stay_inert_strings():
    payload = "__import__('os').system('touch /tmp/never')"
    kwargs = kwargs_from_proto(
        {"x": pb.KwargValue(text=payload), "n": pb.KwargValue(integer=3)}
    )
    assert kwargs == {"x": payload, "n": 3}
    assert type(kwargs["x"]) is str
