"""The trainers layer uses the public API of torchmpc, envs and its own objects: no module of
trainers reads another object's private attribute, and none patches a method or attribute of an
object it did not create (issue 11)."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "trainers"
#: ``obj._name`` where ``obj`` is not ``self``/``cls`` (a private attribute of another object)
PRIVATE = re.compile(r"(?<![\w.])(?!self\b|cls\b)([A-Za-z_]\w*(?:\.\w+)*)\._(?!_)[A-Za-z]\w*")
#: ``obj.attr = lambda ...`` (a method replaced on an object)
PATCH = re.compile(r"^\s*[A-Za-z_][\w.]*\.[A-Za-z_]\w*\s*=\s*lambda\b")
#: names of the standard library's that are private by convention but documented API
ALLOWED = {"argparse._SubParsersAction", "_EventFile._count"}


def _code_lines(path):
    for k, line in enumerate(path.read_text().splitlines(), 1):
        code = line.split("#", 1)[0]
        code = re.sub(r"(\"\"\"|''').*?\1|\"[^\"]*\"|'[^']*'", "", code)   # strings on the line
        yield k, code


def _hits(pattern):
    out = []
    for path in sorted(ROOT.rglob("*.py")):
        in_doc = False
        for k, code in _code_lines(path):
            if code.count('"""') % 2 == 1:
                in_doc = not in_doc
            if in_doc:
                continue
            for m in pattern.finditer(code):
                if m.group(0) not in ALLOWED:
                    out.append(f"{path.relative_to(ROOT.parent)}:{k}: {m.group(0)}")
    return out


def test_no_private_attribute_of_another_object_is_read():
    assert _hits(PRIVATE) == []


def test_no_method_is_replaced_by_a_lambda():
    assert _hits(PATCH) == []


def test_the_patterns_find_what_they_name():
    assert PRIVATE.search("x = adapter._theta[0]") and not PRIVATE.search("self._theta = 1")
    assert PATCH.search("    c.weighting.update = lambda e: w") and not PATCH.search("f = lambda x: x")
