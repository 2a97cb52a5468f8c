#!/usr/bin/env python3
"""File-level import circles in the workspace's crates (docs/architecture.md#no-circles).

For each crate (a directory with Cargo.toml and src/), every .rs file under src/ is a node;
an edge a -> b means code in a (comments and doc comments left out) names a path `crate::...`,
`super::...` or `self::...` that resolves to the module file b. Prints every strongly connected
component of more than one file and exits 1 if there is one; `--crate DIR` limits it to some
crates; `--allow` lists circles known and left (printed, not failing).

    python3 scripts/import_cycles.py            # all crates
    python3 scripts/import_cycles.py --crate node --crate proto
"""

import argparse
import os
import re
import sys

IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def strip_comments(src):
    """The code of a Rust file without // and /* */ comments or string literals' contents."""
    out, i, n = [], 0, len(src)
    while i < n:
        c = src[i]
        if src.startswith("//", i):
            j = src.find("\n", i)
            i = n if j < 0 else j
        elif src.startswith("/*", i):
            depth, i = 1, i + 2
            while i < n and depth:
                if src.startswith("/*", i):
                    depth, i = depth + 1, i + 2
                elif src.startswith("*/", i):
                    depth, i = depth - 1, i + 2
                else:
                    i += 1
        elif c == '"':
            j = i + 1
            while j < n and src[j] != '"':
                j += 2 if src[j] == "\\" else 1
            out.append('""')
            i = j + 1
        elif c == "r" and re.match(r'r#*"', src[i:i + 8]) and (i == 0 or not src[i - 1].isalnum()):
            hashes = re.match(r"r(#*)\"", src[i:]).group(1)
            end = src.find('"' + hashes, i + 2 + len(hashes))
            out.append('""')
            i = n if end < 0 else end + 1 + len(hashes)
        elif c == "'" and re.match(r"'(\\.|[^\\'])'", src[i:i + 4]):
            m = re.match(r"'(\\.[^']*|[^\\'])'", src[i:])
            out.append("' '")
            i += len(m.group(0)) if m else 1
        else:
            out.append(c)
            i += 1
    return "".join(out)


def expand(text, pos):
    """Paths of the use tree starting at text[pos] (after `crate::`), as lists of segments."""
    paths, segs = [], []
    while True:
        while pos < len(text) and text[pos].isspace():
            pos += 1
        if pos < len(text) and text[pos] == "{":
            pos += 1
            while True:
                sub, pos = expand(text, pos)
                paths += [segs + p for p in sub]
                while pos < len(text) and text[pos] in " \n\t\r":
                    pos += 1
                if pos < len(text) and text[pos] == ",":
                    pos += 1
                    while pos < len(text) and text[pos].isspace():
                        pos += 1
                    if pos < len(text) and text[pos] == "}":
                        return paths, pos + 1
                    continue
                return paths, pos + 1 if pos < len(text) and text[pos] == "}" else pos
        m = IDENT.match(text, pos)
        if not m:
            paths.append(segs)
            return paths, pos
        segs = segs + [m.group(0)]
        pos = m.end()
        if text.startswith("::", pos):
            pos += 2
            continue
        paths.append(segs)
        return paths, pos


def inline_mods(code):
    """(start, end, name) of every inline `mod name { ... }` block in `code` (no comments or
    strings left), so paths inside one resolve from that module: `super::` in a file's
    `mod tests { use super::*; }` is the file itself, not its parent."""
    out = []
    for m in re.finditer(r"\bmod\s+([A-Za-z_][A-Za-z0-9_]*)\s*\{", code):
        depth, i = 1, m.end()
        while i < len(code) and depth:
            depth += {"{": 1, "}": -1}.get(code[i], 0)
            i += 1
        out.append((m.end(), i, m.group(1)))
    return out


def scope_at(me, blocks, pos):
    """The module path at `pos`: the file's module and the inline modules around `pos`."""
    return list(me) + [name for (a, b, name) in sorted(blocks) if a <= pos < b]


def module_files(src_dir):
    """Module path (tuple) -> file, for every .rs file under src_dir."""
    mods = {}
    for root, _, files in os.walk(src_dir):
        for f in files:
            if not f.endswith(".rs"):
                continue
            rel = os.path.relpath(os.path.join(root, f), src_dir)[:-3].split(os.sep)
            if rel[-1] == "mod":
                rel = rel[:-1]
            if rel in (["lib"], ["main"]):
                rel = []
            elif rel[0] == "bin":
                continue
            mods[tuple(rel)] = os.path.join(root, f)
    return mods


def resolve(mods, segs):
    """The file of the longest prefix of `segs` that is a module."""
    for k in range(len(segs), -1, -1):
        if tuple(segs[:k]) in mods:
            return mods[tuple(segs[:k])]
    return None


def edges_of(crate_dir):
    src = os.path.join(crate_dir, "src")
    mods = module_files(src)
    by_file = {f: m for m, f in mods.items()}
    edges = {f: set() for f in by_file}
    for f, me in by_file.items():
        with open(f, encoding="utf-8") as fh:
            code = strip_comments(fh.read())
        blocks = inline_mods(code)
        # A `mod x;` file's own module for `self::`; `super::` is its parent (from inside an
        # inline module, that module's parent).
        for m in re.finditer(r"(?<!::)\b(crate|super|self)::", code):
            paths, _ = expand(code, m.end())
            here = scope_at(me, blocks, m.start())
            base = {"crate": [], "self": here, "super": here[:-1]}[m.group(1)]
            for p in paths:
                b, q = list(base), list(p)
                while q and q[0] == "super":  # super::super::
                    b, q = b[:-1], q[1:]
                t = resolve(mods, b + q)
                # Naming the crate root (lib.rs) is not an import of a sibling file.
                if t and t != f and by_file[t] != ():
                    edges[f].add(t)
        # A path relative to this module through one of its own child modules
        # (`use child::X;`, `child::f()`) imports that child as surely as `self::child` does.
        for m in re.finditer(r"(?<![:\w])([A-Za-z_][A-Za-z0-9_]*)::", code):
            child = tuple(scope_at(me, blocks, m.start())) + (m.group(1),)
            if child not in mods:
                continue
            paths, _ = expand(code, m.end())
            for p in paths:
                t = resolve(mods, list(child) + p)
                if t and t != f:
                    edges[f].add(t)
    return edges


def sccs(edges):
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def self_test():
    """The checker finds a circle through a grouped `use` and `super::`, and ignores one that
    exists only in comments, strings or `mod` declarations."""
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        os.makedirs(os.path.join(d, "src", "b"))
        files = {
            "lib.rs": "pub mod a;\npub mod b;\npub mod c;\n",
            "a.rs": "use crate::{c::X, b::inner::{Y, Z}};\n",
            "b/mod.rs": "pub mod inner;\n",
            "b/inner.rs": "pub struct Y; pub struct Z;\nfn f() { super::super::c::g(); }\n",
            "c.rs": "// use crate::a;\nconst S: &str = \"crate::a::q\";\npub fn g() {}\npub struct X;\n",
        }
        for f, t in files.items():
            with open(os.path.join(d, "src", f), "w") as fh:
                fh.write(t)
        rel = lambda fs: sorted(os.path.relpath(f, d) for f in fs)  # noqa: E731
        e = {os.path.relpath(k, d): rel(v) for k, v in edges_of(d).items()}
        assert e["src/a.rs"] == ["src/b/inner.rs", "src/c.rs"], e
        assert e["src/b/inner.rs"] == ["src/c.rs"], e
        assert e["src/c.rs"] == [] and e["src/b/mod.rs"] == [], e
        assert sccs(edges_of(d)) == [], "no circle yet"
        with open(os.path.join(d, "src", "c.rs"), "a") as fh:
            fh.write("fn h() { crate::a::q(); }\n")
        got = [rel(c) for c in sccs(edges_of(d))]
        assert got == [["src/a.rs", "src/b/inner.rs", "src/c.rs"]], got
        # A parent that names its child by a relative path, and the child that reads the
        # parent back (`use super::*`), is a circle too.
        with open(os.path.join(d, "src", "b", "mod.rs"), "a") as fh:
            fh.write("use inner::Y;\npub struct W;\n")
        with open(os.path.join(d, "src", "b", "inner.rs"), "a") as fh:
            fh.write("use super::*;\n")
        got = [rel(c) for c in sccs(edges_of(d))]
        assert any({"src/b/inner.rs", "src/b/mod.rs"} <= set(c) for c in got), got
        # Inside an inline module, `super::` is the file's own module.
        with open(os.path.join(d, "src", "lib.rs"), "a") as fh:
            fh.write("pub mod d;\n")
        with open(os.path.join(d, "src", "d.rs"), "w") as fh:
            fh.write("pub fn k() {}\n#[cfg(test)]\nmod tests {\n    use super::*;\n    fn t() { k(); }\n}\n")
        assert edges_of(d)[os.path.join(d, "src", "d.rs")] == set(), "tests' super is the file"
    print("import_cycles self-test: ok")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--crate", action="append", help="crate directory (default: all members)")
    ap.add_argument("--root", default=os.path.join(os.path.dirname(__file__), ".."))
    ap.add_argument("--self-test", action="store_true", help="check the checker, then run")
    a = ap.parse_args()
    if a.self_test:
        self_test()
    root = os.path.abspath(a.root)
    crates = a.crate or sorted(
        d for d in [".", *os.listdir(root)]
        if os.path.isfile(os.path.join(root, d, "Cargo.toml"))
        and os.path.isdir(os.path.join(root, d, "src"))
    )
    found = 0
    for c in crates:
        d = os.path.join(root, c)
        comps = sccs(edges_of(d))
        files = len(module_files(os.path.join(d, "src")))
        name = "skysep (src/)" if c == "." else c + "/"
        if not comps:
            print(f"{name}: {files} files, no circles")
        for comp in comps:
            found += 1
            rel = [os.path.relpath(f, root) for f in comp]
            print(f"{name}: circle of {len(rel)}: " + ", ".join(rel))
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
