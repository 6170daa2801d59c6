"""Regenerate the README's node catalogue from the node declarations."""

import os
import re
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from nodegraph.cli import catalogue  # noqa: E402

path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "README.md")
text = open(path, encoding="utf-8").read()
new = re.sub(r"(<!-- catalogue:start -->\n).*?(<!-- catalogue:end -->)",
             lambda m: m.group(1) + catalogue(markdown=True, package_only=True) + m.group(2), text, flags=re.S)
open(path, "w", encoding="utf-8").write(new)
print(f"updated {path}")
