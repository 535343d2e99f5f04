"""The docstrings of perm._perm come from one source, the headers' doc comments (native/python/tools/
gen_docstrings.py writes native/python/src/docstrings.inl, which is committed): the committed copy must be what
the generator makes now, and the module must show that text."""
import importlib.util
import pathlib
import subprocess
import sys

import pytest

import perm

REPO = pathlib.Path(__file__).resolve().parents[3]
TOOL = REPO / "native" / "python" / "tools" / "gen_docstrings.py"
COMMITTED = REPO / "native" / "python" / "src" / "docstrings.inl"


def _load_tool():
    spec = importlib.util.spec_from_file_location("gen_docstrings", TOOL)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_committed_docstrings_are_current(tmp_path):
    # regenerate into a temporary folder: a header comment edited without rerunning the tool fails here
    r = subprocess.run([sys.executable, str(TOOL), "--out", str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    fresh = (tmp_path / "docstrings.inl").read_text(encoding="utf-8")
    assert fresh == COMMITTED.read_text(encoding="utf-8"), (
        "native/python/src/docstrings.inl is stale: run /usr/bin/python3 native/python/tools/gen_docstrings.py")
    check = subprocess.run([sys.executable, str(TOOL), "--check"], capture_output=True, text=True)
    assert check.returncode == 0, check.stderr


def test_the_module_shows_the_header_text():
    g = _load_tool()
    docs = g.collect()
    # the untagged text plus the `Python:` paragraph above the declaration (perm/scalp.h: Head::sample_roots)
    text, where, explicit = docs[("Head", "sample_roots")][0]
    assert where.startswith("native/include/perm/scalp.h:") and not explicit
    assert "named tuple" in text and "*spacing" not in text  # the Python paragraph is in, the C++ one is not
    assert text in perm.Head.sample_roots.__doc__
    # a `Python Scope.name:` paragraph for a name bound in Python only (Head.vertices: a property)
    text, where, _explicit = [d for d in docs[("Head", "vertices")] if d[2]][0]
    assert where.startswith("native/include/perm/scalp.h:")
    assert text in perm.Head.vertices.__doc__
    # a comment written for both languages (no tag) is the docstring as it stands
    text = docs[("perm", "uv_to_texel")][0][0]
    assert text in perm.scalp.uv_to_texel.__doc__
    # the class docstring of a bound class
    assert docs[("perm", "Head")][0][0] == perm.Head.__doc__


def test_model_wrappers_take_the_native_text():
    # perm.Model's pass-through methods carry PermModel's docstring (the header's), not a copy of their own
    native = perm._perm.PermModel.sample_beta.__doc__
    assert perm.Model.sample_beta.__doc__ and perm.Model.sample_beta.__doc__ in native
    assert perm.Model.grad_enabled.__doc__ == perm._perm.PermModel.grad_enabled.__doc__.strip()


def _header_dir(tmp_path, text):
    inc = tmp_path / "include" / "perm"
    inc.mkdir(parents=True)
    (inc / "x.h").write_text(text, encoding="utf-8")
    return inc


def test_comment_rules(tmp_path, monkeypatch):
    g = _load_tool()
    header = """// File comment: documents nothing (a blank line follows).

namespace perm {

// Both languages: first line
// joined to the second.
//   an indented line keeps its own line
//
// C++: only for C++ readers.
//
// Python: only for Python readers.
int f(const float* x, size_t n);

struct S {
  float a = 1;  // trailing comment
  // Python S.b: a Python-only property, documented beside what it wraps.
  float c = 2;
};

}  // namespace perm
"""
    monkeypatch.setattr(g, "INCLUDE", str(_header_dir(tmp_path, header)))
    monkeypatch.setattr(g, "NATIVE", str(tmp_path))
    docs = g.collect()
    assert docs[("perm", "f")][0][0] == ("Both languages: first line joined to the second.\n"
                                         "  an indented line keeps its own line\n\nonly for Python readers.")
    assert docs[("S", "a")][0][0] == "trailing comment"
    assert docs[("S", "b")][0][:1] == ("a Python-only property, documented beside what it wraps.",)
    assert ("S", "c") not in docs  # the block held only the explicit paragraph
    assert not any(k[1] == "namespace" or "File" in v[0][0] for k, v in docs.items())


def test_a_used_key_without_a_comment_fails(tmp_path, monkeypatch):
    g = _load_tool()
    src = tmp_path / "src"
    src.mkdir()
    (src / "bind_x.cpp").write_text('m.def("g", &g, PERM_DOC(perm, g));\n', encoding="utf-8")
    monkeypatch.setattr(g, "INCLUDE", str(_header_dir(tmp_path, "namespace perm {\nint g();\n}\n")))
    monkeypatch.setattr(g, "NATIVE", str(tmp_path))
    monkeypatch.setattr(g, "BIND_DIR", str(src))
    with pytest.raises(g.DocError, match=r"PERM_DOC\(perm, g\) has no doc comment"):
        g.render(g.collect(), g.used_keys())
    assert g.main(["--out", str(tmp_path / "out")]) == 2
    assert not (tmp_path / "out" / "docstrings.inl").exists()


def test_a_python_paragraph_restating_its_own_declaration_fails(tmp_path, monkeypatch):
    # one wording per contract: `Python S.f:` above S::f itself duplicates the untagged text's role
    g = _load_tool()
    header = """namespace perm {

struct S {
  // Both languages.
  //
  // Python S.f: the same contract again, in other words.
  int f();
  // Python S.g: a member documented only for Python, under its own key.
  float g = 0;
  // Python S.h: a property bound in Python only, documented next to what it wraps.
  float wrapped = 0;
};

// One overload.
//
// Python perm.k: the text the binding shows for both overloads.
int k(int a);
// The other overload.
int k(float a);

}  // namespace perm
"""
    monkeypatch.setattr(g, "INCLUDE", str(_header_dir(tmp_path, header)))
    monkeypatch.setattr(g, "NATIVE", str(tmp_path))
    with pytest.raises(g.DocError) as e:
        g.collect()
    lines = str(e.value).splitlines()
    assert len(lines) == 2, lines
    assert "include/perm/x.h:4: `Python S.f:`" in lines[0], lines[0]  # file:line of the block, and the key
    assert "include/perm/x.h:8: `Python S.g:`" in lines[1], lines[1]
    assert all("names the declaration it documents" in ln for ln in lines)
    # the legitimate cases pass: a Python-only name beside what it wraps, and the overload pick
    fixed = header.replace("  //\n  // Python S.f: the same contract again, in other words.\n", "")
    fixed = fixed.replace("  // Python S.g: a member documented only for Python, under its own key.",
                          "  // Python: a member documented for Python in its own paragraph.")
    (tmp_path / "include" / "perm" / "x.h").write_text(fixed, encoding="utf-8")
    docs = g.collect()
    assert docs[("S", "f")][0][0] == "Both languages."
    assert docs[("S", "g")][0][0] == "a member documented for Python in its own paragraph."
    assert docs[("S", "h")][0][:1] == ("a property bound in Python only, documented next to what it wraps.",)
    src = tmp_path / "src"
    src.mkdir()
    (src / "bind_x.cpp").write_text('m.def("k", &k, PERM_DOC(perm, k));\n', encoding="utf-8")
    monkeypatch.setattr(g, "BIND_DIR", str(src))
    assert "the text the binding shows for both overloads." in g.render(docs, g.used_keys())
    assert "very declaration it documents" in g.__doc__  # the tool's docstring states the rule
