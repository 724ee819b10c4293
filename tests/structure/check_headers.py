#!/usr/bin/env python3
"""Rules every header under include/fcm keeps (ctest: header_rules); one line per violation, exit 1.

- It opens fcm's namespaces only through the ABI namespace (`namespace fcm::inline FCM_ABI ...`) and includes
  fcm/core/abi.hpp itself, so mixing build flags across translation units cannot violate the ODR
  (include/fcm/core/abi.hpp).
- A macro it defines does not outlive it (#undef before the end), except the public ones listed here and the
  FCM_DETAIL_ ones of core/abi.hpp that FCM_ABI expands to.
"""
import pathlib
import re
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]
INCLUDE = ROOT / "include" / "fcm"
PUBLIC_MACROS = {"FCM_ABI", "FCM_VERSION_MAJOR", "FCM_VERSION_MINOR", "FCM_VERSION_PATCH"}

problems = []
for path in sorted(INCLUDE.rglob("*.hpp")):
    rel = path.relative_to(ROOT)
    text = path.read_text()
    code = re.sub(r"//[^\n]*", "", text)
    for m in re.finditer(r"^namespace fcm\b([^{]*)\{", code, re.M):
        if not m.group(1).startswith("::inline FCM_ABI"):
            line = code[: m.start()].count("\n") + 1
            problems.append(f"{rel}:{line}: opens namespace fcm outside the ABI namespace "
                            "(write `namespace fcm::inline FCM_ABI {`)")
    if path.name != "abi.hpp" and re.search(r"^namespace fcm\b", code, re.M) and \
            '#include "fcm/core/abi.hpp"' not in text:
        problems.append(f"{rel}: opens fcm's namespace but does not include fcm/core/abi.hpp")
    defined = re.findall(r"^\s*#\s*define\s+(\w+)", code, re.M)
    undefined = set(re.findall(r"^\s*#\s*undef\s+(\w+)", code, re.M))
    for name in defined:
        if name in PUBLIC_MACROS or name in undefined:
            continue
        if path.name == "abi.hpp" and name.startswith("FCM_DETAIL_ABI"):
            continue
        problems.append(f"{rel}: macro {name} leaks out of the header (#undef it, or use a constexpr function)")

for p in problems:
    print(p)
print(f"header rules: {len(list(INCLUDE.rglob('*.hpp')))} headers, {len(problems)} problems")
sys.exit(1 if problems else 0)
