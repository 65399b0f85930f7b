"""The command line the header generators share (gen_force_tables.py, gen_param_table.py): write the header,
or with ``--check`` exit 1 if the one in the tree is not what the generator makes."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def write_or_check(header: Path, text: str, description: str, argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--check", action="store_true", help=f"exit 1 if {header.name} differs from a fresh one")
    args = ap.parse_args(argv)
    if args.check:
        if not header.exists() or header.read_text() != text:
            print(f"{header} is stale: rerun {Path(sys.argv[0]).name}", file=sys.stderr)
            return 1
        return 0
    header.write_text(text)
    print(f"wrote {header}")
    return 0
