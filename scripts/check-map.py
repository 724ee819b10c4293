#!/usr/bin/env python3
"""Keeps docs/map.md true: every file it cites exists, and every symbol link points at the line that defines it.

    scripts/check-map.py          check (ctest runs this); exit 1 with one line per problem
    scripts/check-map.py --fix    rewrite the line anchors of symbols that moved, then check

The map cites code two ways:
  [`Name`](../include/fcm/x/y.hpp#L42)      a symbol and the line that defines it
  [`Class::member`](../include/fcm/x/y.hpp#L42)   a member, looked for after the class's own definition
  `include/fcm/x/y.hpp`                     a file (also tests/, examples/, scripts/, docs/, bench/, models/)
A definition line is the first that declares the name as a type (`class Name`, `struct Name`, `concept Name`,
`enum class Name`, `using Name =`, a constexpr variable), else the first where it is followed by `(`, ` = ` or
`{` outside a comment (a function or a variable).
"""
import pathlib
import re
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
MAP = ROOT / "docs" / "map.md"
LINK = re.compile(r"\[`([A-Za-z_][\w:<>~]*)`\]\(\.\./([^)#\s]+)#L(\d+)\)")
FILE = re.compile(r"`((?:include|tests|examples|scripts|docs|bench|models|configs)/[\w./-]+)`")


def definition_line(lines, name, start=0):
    """1-based line of the first declaration of `name` at or after line index `start`, else None."""
    n = re.escape(name)
    type_like = [
        rf"\b(class|struct|concept|union)\s+{n}\b(?!\s*;)",
        rf"\benum(\s+class)?\s+{n}\b",
        rf"\busing\s+{n}\s*=",
        rf"\bconstexpr\b.*\b{n}\s*(=|\{{)",
    ]
    # A function or variable: the name right after a type (not after `.`, `->` or `(`), then `(`, `=` or `{`.
    value_like = [rf"(^|[\s*&>]|::){n}\s*(\(|=[^=]|\{{)"]
    for patterns in (type_like, value_like):
        for i in range(start, len(lines)):
            code = lines[i].split("//", 1)[0]
            if any(re.search(p, code) for p in patterns):
                return i + 1
    return None


def locate(path, symbol):
    lines = path.read_text().split("\n")
    parts = [p for p in symbol.split("::") if p]
    line, start = None, 0
    for p in parts:
        bare = re.sub(r"<.*", "", p)
        line = definition_line(lines, bare, start)
        if line is None:
            return None
        start = line - 1 if p is parts[-1] else line
    return line


def main():
    fix = "--fix" in sys.argv[1:]
    text = MAP.read_text()
    problems = []

    def relink(m):
        symbol, rel, cited = m.group(1), m.group(2), int(m.group(3))
        path = ROOT / rel
        if not path.is_file():
            problems.append(f"docs/map.md: `{symbol}` cites {rel}, which does not exist")
            return m.group(0)
        line = locate(path, symbol)
        if line is None:
            problems.append(f"docs/map.md: `{symbol}` is not defined in {rel}")
            return m.group(0)
        if line != cited:
            if fix:
                return f"[`{symbol}`](../{rel}#L{line})"
            problems.append(f"docs/map.md: `{symbol}` is defined at {rel}:{line}, the map says line {cited} "
                            "(scripts/check-map.py --fix)")
        return m.group(0)

    new_text = LINK.sub(relink, text)
    for m in FILE.finditer(new_text):
        rel = m.group(1).rstrip(".")
        if not (ROOT / rel).exists() and not any(ch in rel for ch in "*{"):
            problems.append(f"docs/map.md: cites {rel}, which does not exist")
    if not LINK.search(new_text):
        problems.append("docs/map.md: no symbol links found (expected [`Name`](../path#Lnn))")
    if fix and new_text != text:
        MAP.write_text(new_text)
    for p in sorted(set(problems)):
        print(p)
    links = len(LINK.findall(new_text))
    print(f"check-map: {links} symbol links, {len(set(problems))} problems")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
