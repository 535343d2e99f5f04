"""Write native/python/src/docstrings.inl: the Python docstrings of perm._perm, taken from the doc comments
of the C++ headers (native/include/perm), so that each contract is written once, next to its declaration.

    /usr/bin/python3 native/python/tools/gen_docstrings.py           # rewrite the file (only when it changes)
    /usr/bin/python3 native/python/tools/gen_docstrings.py --check   # exit 1 when the file is stale
    ... --out DIR                                                     # write DIR/docstrings.inl instead

The bindings name a docstring as PERM_DOC(Scope, name): the `//` comment block directly above the declaration
of `name` in `Scope`, where Scope is the innermost class or struct holding the declaration, or the innermost
namespace for a free function, class or constant (`perm` for perm::x, `groom` for perm::groom::x). A single
`// ...` comment at the end of a one-line declaration documents it too when no block stands above it. A block
separated from the next line by a blank line documents nothing (file and section comments). Only the keys the
bindings use are written; a key used but documented nowhere is an error, and so is a key documented on two
declarations (overloads) unless one `Python Scope.name:` paragraph says which text the binding shows.

Inside a block, paragraphs (ended by an empty `//` line or by the next tag) may start with a tag:
    C++: ...              only for C++ readers (pointers, out-arrays, thread-safety of internals): left out
    Python: ...           only for Python readers (numpy dtypes, keyword arguments, returned tuples)
    Python Scope.name: ...  the docstring of a bound name that has no C++ declaration of its own (a
                          property or a wrapper written in the binding), kept next to what it wraps
Untagged paragraphs are for both. A contract is worded once: a `Python Scope.name:` paragraph that names the
key of the very declaration it documents is an error (file:line and the key), since the untagged text (with
`C++:` / `Python:` paragraphs for what only one reader needs) is that docstring already; the one exception is
the overload case above, where the key is documented on more than one declaration and the paragraph picks
the text the binding shows. In the docstring, a paragraph's lines are joined with spaces, except that a
line indented further (a formula, a list) keeps its own line; paragraphs are separated by an empty line.
"""
import argparse
import os
import re
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
PY_DIR = os.path.dirname(HERE)                       # native/python
NATIVE = os.path.dirname(PY_DIR)                     # native
INCLUDE = os.path.join(NATIVE, "include", "perm")
BIND_DIR = os.path.join(PY_DIR, "src")
OUT_NAME = "docstrings.inl"

KEY_USE = re.compile(r"PERM_DOC\(\s*(\w+)\s*,\s*(\w+)\s*\)")
TAG = re.compile(r"^(C\+\+|Python)(?: (\w+)\.(\w+))?:(?: (.*)|$)")
SCOPE_OPEN = re.compile(r"(?:^|[;{}]|\b(?:public|private|protected):)\s*(?:template\s*<[^>]*>\s*)?(namespace|class|struct|union)\s+(?:\[\[[^\]]*\]\]\s*)?"
                        r"([\w:]*)[^;()]*$")


class DocError(Exception):
    pass


def strip_code(line, in_block_comment):
    """The code of a line: string and char literals emptied, comments dropped. Returns (code, comment, state)."""
    out, i, n = [], 0, len(line)
    comment = None
    while i < n:
        if in_block_comment:
            end = line.find("*/", i)
            if end < 0:
                return "".join(out), comment, True
            i, in_block_comment = end + 2, False
            continue
        c = line[i]
        if line.startswith("//", i):
            comment = line[i + 2:]
            break
        if line.startswith("/*", i):
            in_block_comment, i = True, i + 2
            continue
        if c in "\"'":
            j = i + 1
            while j < n and line[j] != c:
                j += 2 if line[j] == "\\" else 1
            out.append(c + c)
            i = j + 1
            continue
        out.append(c)
        i += 1
    return "".join(out), comment, in_block_comment


def declared_name(decl):
    """The name a declaration (its code up to the first ';' or '{') introduces, or None."""
    d = re.sub(r"^\s*template\s*<[^>]*>\s*", "", decl).strip()
    if not d or d.startswith("#") or d.startswith("}") or d.startswith(("public:", "private:", "protected:")):
        return None
    m = re.match(r"(?:enum\s+(?:class\s+)?|class\s+|struct\s+|union\s+)(?:\[\[[^\]]*\]\]\s*)?(\w+)", d)
    if m:
        return m.group(1)
    m = re.match(r"using\s+(\w+)\s*=", d)
    if m:
        return m.group(1)
    paren, eq = d.find("("), d.find("=")
    if paren >= 0 and (eq < 0 or paren < eq):
        head = d[:paren]
        m = re.search(r"operator\s*\S+\s*$", head)
        if m:
            return None
        m = re.search(r"(~?\w+)\s*$", head)
        return m.group(1) if m else None
    m = re.match(r"(.*?)\s*(?:=|;|\{|\[|$)", d)
    m = re.search(r"(\w+)\s*$", m.group(1)) if m else None
    return m.group(1) if m else None


def paragraphs(lines):
    """Split a comment block (text after '//') into [tag, scope, name, [lines]] paragraphs."""
    paras, cur = [], None
    for raw in lines:
        text = raw[1:] if raw.startswith(" ") else raw
        if not text.strip():
            cur = None
            continue
        m = TAG.match(text)
        if m:
            cur = [m.group(1), m.group(2), m.group(3), []]
            paras.append(cur)
            if m.group(4):
                cur[3].append(m.group(4))
            continue
        if cur is None:
            cur = [None, None, None, []]
            paras.append(cur)
        cur[3].append(text)
    return paras


def join_paragraph(lines):
    out = ""
    for ln in lines:
        if not out:
            out = ln.strip()
        elif ln.startswith(" "):
            out += "\n" + ln.rstrip()
        else:
            out += " " + ln.strip()
    return out


def docstring(paras):
    return "\n\n".join(join_paragraph(p[3]) for p in paras if p[0] != "C++" and p[1] is None and p[3])


def parse_header(path, docs, decls=None, self_named=None):
    """Add {(scope, name): [(text, 'file:line', explicit)]} for every documented declaration of the header at
    path; with decls, also {(scope, name): [(path, line)]} for every declaration and
    {('}', class): [(path, line of its closing brace)]}; with self_named, also [('file:line', key)] for every
    `Python Scope.name:` paragraph whose key is that of the declaration its block documents."""
    rel = os.path.relpath(path, os.path.dirname(NATIVE))
    with open(path, encoding="utf-8") as f:
        lines = f.read().split("\n")
    stack = []           # one entry per open brace: the scope name, or None (a body, an initialiser)
    statement = ""       # code since the last ';', '{' or '}'
    block, block_line = [], 0
    in_comment = False
    pending = None       # (paras, line) of a block waiting for the declaration below it
    decl, decl_line, decl_scope = "", 0, None

    def scope():
        return stack[-1] if stack and stack[-1] is not None else None

    def add(key, text, where, explicit=False):
        if text:
            docs.setdefault(key, []).append((text, where, explicit))

    def take_block(next_is_blank):
        nonlocal pending
        paras = paragraphs(block)
        for p in paras:
            if p[1] is not None:
                add((p[1], p[2]), join_paragraph(p[3]), f"{rel}:{block_line}", True)
        pending = None if next_is_blank else (paras, block_line)

    for no, line in enumerate(lines, 1):
        stripped = line.strip()
        if not in_comment and stripped.startswith("//"):
            if not block:
                block_line = no
            block.append(stripped[2:])
            continue
        if block:
            take_block(not stripped)
            block = []
        code, trailing, in_comment = strip_code(line, in_comment)
        if stripped.startswith("#"):
            statement = ""    # a preprocessor line ends no statement but belongs to none
            code = ""
        line_scope, fresh = scope(), not statement.strip()
        if pending is not None and not decl:
            if stripped.startswith(("#", "namespace ", "}")):
                pending = None        # a comment above a preprocessor line or a namespace documents nothing
            else:
                decl_scope, decl_line = line_scope, no
        if pending is not None:
            decl += " " + code
        for c in code:
            if c == "{":
                m = SCOPE_OPEN.search(statement)
                stack.append(m.group(2).split("::")[-1] if m and m.group(2) else None)
                statement = ""
            elif c == "}":
                if stack:
                    closed = stack.pop()
                    if decls is not None and closed:
                        decls.setdefault(("}", closed), []).append((path, no))
                statement = ""
            elif c == ";":
                statement = ""
            else:
                statement += c
        if decls is not None and fresh and line_scope and stripped and not stripped.startswith(("//", "#")):
            name = declared_name(re.split(r"[;{]", code, 1)[0])
            if name:
                decls.setdefault((line_scope, name), []).append((path, no))
        if pending is not None and (";" in decl or "{" in decl or no - decl_line > 8):
            name = declared_name(re.split(r"[;{]", decl, 1)[0])
            if name and decl_scope:
                add((decl_scope, name), docstring(pending[0]), f"{rel}:{pending[1]}")
                if self_named is not None:
                    self_named += [(f"{rel}:{pending[1]}", (decl_scope, name)) for p in pending[0]
                                   if p[1] is not None and (p[1], p[2]) == (decl_scope, name)]
            pending, decl = None, ""
        elif pending is None and not decl and fresh and trailing and trailing.strip() and re.search(r"[;{]", code):
            name = declared_name(re.split(r"[;{]", code, 1)[0])
            if name and line_scope:
                add((line_scope, name), trailing.strip(), f"{rel}:{no}")
    return docs


def used_keys():
    keys = {}
    for fn in sorted(os.listdir(BIND_DIR)):
        if fn.endswith(".cpp"):
            with open(os.path.join(BIND_DIR, fn), encoding="utf-8") as f:
                for no, line in enumerate(f, 1):
                    for m in KEY_USE.finditer(line):
                        keys.setdefault((m.group(1), m.group(2)), f"native/python/src/{fn}:{no}")
    return keys


def collect():
    """{(scope, name): [(text, 'file:line', explicit)]} of every documented declaration of the headers."""
    docs, self_named = {}, []
    for root, _dirs, files in os.walk(INCLUDE):
        for fn in sorted(files):
            if fn.endswith(".h"):
                parse_header(os.path.join(root, fn), docs, self_named=self_named)
    check_self_named(docs, self_named)
    return docs


def check_self_named(docs, self_named):
    """A `Python Scope.name:` paragraph naming its own declaration's key restates the untagged text: an error,
    unless the key is documented on more than one declaration (overloads) and the paragraph picks the one."""
    bad = [f"{where}: `Python {key[0]}.{key[1]}:` names the declaration it documents: merge it into the "
           f"untagged text (for both readers; `Python:` / `C++:` paragraphs for what only one needs)"
           for where, key in self_named if sum(1 for d in docs.get(key, []) if not d[2]) < 2]
    if bad:
        raise DocError("\n".join(bad))


def render(docs, keys):
    missing = [f"{where}: PERM_DOC({k[0]}, {k[1]}) has no doc comment in native/include/perm"
               for k, where in sorted(keys.items()) if k not in docs]
    if missing:
        raise DocError("\n".join(missing))
    chosen = {}
    for key, where in sorted(keys.items()):
        found = docs[key]
        explicit = [d for d in found if d[2]]
        if len(explicit) > 1 or (not explicit and len(found) > 1):
            places = ", ".join(d[1] for d in (explicit or found))
            raise DocError(f"{where}: PERM_DOC({key[0]}, {key[1]}) is documented more than once ({places}): "
                           f"mark the one for Python with a `Python {key[0]}.{key[1]}:` paragraph")
        chosen[key] = (explicit or found)[0][:2]
    out = ["// Generated by native/python/tools/gen_docstrings.py from the doc comments in native/include/perm:",
           "// edit the header and rerun it (the build and native/tests/python/test_docstrings.py fail on a stale copy).",
           "#pragma once", "",
           "#define PERM_DOC(scope, name) ::perm::py::doc::scope##__##name", "",
           "namespace perm::py::doc {", ""]
    for key in sorted(keys):
        text, where = chosen[key]
        if ')doc"' in text:
            raise DocError(f"{where}: the comment contains ')doc\"'")
        out.append(f"// {where.rsplit(':', 1)[0]}")  # no line number: a header edit above it must not make this file stale
        out.append(f'inline constexpr const char {key[0]}__{key[1]}[] = R"doc({text})doc";')
    out += ["", "}  // namespace perm::py::doc", ""]
    return "\n".join(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="exit 1 when the committed file differs")
    ap.add_argument("--out", default=BIND_DIR, help="folder to write docstrings.inl into")
    args = ap.parse_args(argv)
    try:
        text = render(collect(), used_keys())
    except DocError as e:
        print(f"gen_docstrings: {e}", file=sys.stderr)
        return 2
    path = os.path.join(args.out, OUT_NAME)
    old = None
    if os.path.isfile(path):
        with open(path, encoding="utf-8") as f:
            old = f.read()
    if args.check:
        if old != text:
            print(f"gen_docstrings: {path} is stale: run /usr/bin/python3 native/python/tools/gen_docstrings.py",
                  file=sys.stderr)
            return 1
        return 0
    if old != text:
        os.makedirs(args.out, exist_ok=True)
        with open(path + ".tmp", "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(path + ".tmp", path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
