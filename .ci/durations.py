"""Print the suite's time by test file from pytest's JUnit XML (CI's record of where the
minutes go): ``python3 .ci/durations.py JUNIT.xml``."""

import sys
import xml.etree.ElementTree as ET
from collections import Counter

seconds: Counter[str] = Counter()
counts: Counter[str] = Counter()
for case in ET.parse(sys.argv[1]).iter("testcase"):  # noqa: S314 (our own pytest's file)
    name = case.get("classname") or "?"  # the module (and class) of the test
    seconds[name] += float(case.get("time", 0))
    counts[name] += 1
print(f"ci: suite time by file ({sum(seconds.values()):.0f} s in all)")
for name, total in seconds.most_common(40):
    print(f"ci: {total:8.1f} s {counts[name]:4d} tests  {name}")
