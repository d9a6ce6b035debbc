#!/usr/bin/env python3
"""The crate's structure checks (issue #16), with plain tools: no import cycle between the
source files of src/, and no source file over the line limit.

An edge A -> B means that file A names an item of module B: a `use crate::...`, `use super::...`
or `use self::...` path, or a `crate::x::y` path written inline. Each path is resolved to the
deepest module file that exists (`src/a/b.rs` or `src/a/b/mod.rs`), so naming an item re-exported
by a parent counts as a use of the parent. A parent module's uses of its own descendants (its
`mod x;` declarations and the re-exports that make its interface) are structure, not edges:
a child may use its parent, and a cycle is one between modules that are not nested.

Usage: python3 tools/structure.py [--max-lines N] [--graph]
Prints each cycle (its files, and one import per edge) and each long file; exits 1 if any.
"""

import argparse
import os
import re
import sys

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "src")


def module_of(path):
    """src/a/b.rs -> ['a', 'b']; src/a/mod.rs -> ['a']; src/lib.rs -> []."""
    rel = os.path.relpath(path, ROOT)[:-3].split(os.sep)
    if rel[-1] in ("mod", "lib"):
        rel = rel[:-1]
    return rel


def file_of(parts):
    """The file of the deepest existing module along `parts`, or None."""
    for n in range(len(parts), -1, -1):
        base = os.path.join(ROOT, *parts[:n])
        for cand in ([os.path.join(ROOT, "lib.rs")] if n == 0 else [base + ".rs", os.path.join(base, "mod.rs")]):
            if os.path.isfile(cand):
                return cand
    return None


def strip_comments(text):
    """The code without comments and without its `#[cfg(test)] mod ... { }` blocks: what
    a test uses is not part of the library's structure."""
    text = re.sub(r"/\*.*?\*/", "", text, flags=re.S)
    text = "\n".join(line.split("//")[0] for line in text.splitlines())
    while (m := re.search(r"#\[cfg\(test\)\]\s*mod\s+\w+\s*\{", text)) :
        depth, i = 0, m.end() - 1
        while True:
            depth += {"{": 1, "}": -1}.get(text[i], 0)
            i += 1
            if depth == 0:
                break
        text = text[: m.start()] + text[i:]
    return text


def use_paths(text):
    """Every path a file names: the leaves of `use` trees and inline `crate::` paths."""
    paths = []
    for m in re.finditer(r"\buse\s+([^;]+);", text):
        paths.extend(expand(m.group(1).replace("\n", " ")))
    for m in re.finditer(r"(?<![\w:])crate((?:::\w+)+)", text):
        paths.append(["crate"] + m.group(1).strip(":").split("::"))
    return paths


def expand(tree):
    """`a::{b, c::{d, e}}` -> [[a, b], [a, c, d], [a, c, e]]."""
    tree = tree.strip()
    depth, start = 0, None
    for i, ch in enumerate(tree):
        if ch == "{":
            if depth == 0:
                start = i
            depth += 1
        elif ch == "}":
            depth -= 1
    if start is None:
        head = tree.split(" as ")[0].strip()
        return [[p for p in head.split("::") if p]] if head else []
    prefix = [p for p in tree[:start].strip().rstrip(":").split("::") if p]
    inner = tree[start + 1 : tree.rindex("}")]
    parts, depth, cur = [], 0, ""
    for ch in inner:
        if ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
            continue
        depth += ch == "{"
        depth -= ch == "}"
        cur += ch
    parts.append(cur)
    out = []
    for p in parts:
        if p.strip() in ("", "self"):
            if p.strip() == "self":
                out.append(prefix)
            continue
        out.extend(prefix + sub for sub in expand(p))
    return out


def resolve(path, here):
    """The module parts a path names, from the file at module `here`, or None (an extern)."""
    if not path:
        return None
    if path[0] == "crate":
        return path[1:]
    if path[0] == "super":
        base = list(here)
        while path and path[0] == "super":
            base = base[:-1]
            path = path[1:]
        return base + path
    if path[0] == "self":
        return list(here) + path[1:]
    # A bare first name is a module in scope here (a child, or at the root any top module),
    # else an external crate.
    if file_of(list(here) + path[:1]) not in (None, file_of(list(here))):
        return list(here) + path
    return None


def graph():
    files = []
    for d, _, names in os.walk(ROOT):
        files.extend(os.path.join(d, n) for n in names if n.endswith(".rs"))
    edges = {}
    for f in sorted(files):
        here = module_of(f)
        text = strip_comments(open(f, encoding="utf-8").read())
        for p in use_paths(text):
            parts = resolve(p, here)
            if parts is None:
                continue
            target = file_of(parts)
            if target and target != f and not nested_below(module_of(target), here):
                edges.setdefault(f, {}).setdefault(target, "::".join(p))
    return files, edges


def nested_below(module, parent):
    """Whether `module` lies inside `parent` (a descendant, not itself)."""
    return len(module) > len(parent) and module[: len(parent)] == parent


def cycles(files, edges):
    """Strongly connected components with more than one file (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]
    sys.setrecursionlimit(10000)

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges.get(v, {}):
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

    for f in files:
        if f not in index:
            visit(f)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-lines", type=int, default=600)
    ap.add_argument("--graph", action="store_true", help="also print every edge")
    args = ap.parse_args()
    files, edges = graph()
    rel = lambda f: os.path.relpath(f, os.path.join(ROOT, ".."))
    bad = False
    if args.graph:
        for a in sorted(edges):
            for b, via in sorted(edges[a].items()):
                print(f"{rel(a)} -> {rel(b)}  ({via})")
    for comp in cycles(files, edges):
        bad = True
        print("import cycle: " + ", ".join(rel(f) for f in comp))
        members = set(comp)
        for a in comp:
            for b, via in sorted(edges.get(a, {}).items()):
                if b in members:
                    print(f"  {rel(a)} -> {rel(b)}  (use {via})")
    for f in sorted(files):
        n = sum(1 for _ in open(f, encoding="utf-8"))
        if n > args.max_lines:
            bad = True
            print(f"too long: {rel(f)} has {n} lines (at most {args.max_lines})")
    if not bad:
        print(f"structure: {len(files)} files, no import cycle, none over {args.max_lines} lines")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
