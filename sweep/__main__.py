"""``python -m emass.sweep ...`` (or ``... design ...``): as ``emass sweep`` / ``emass design``, without
loading the other parts' commands."""

from __future__ import annotations

import argparse
import sys

from emass.protocol.errors import EmassError

from .cli import register


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m emass.sweep")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    register(sub)
    argv = sys.argv[1:] if argv is None else argv
    args = parser.parse_args(argv if argv[:1] == ["design"] else ["sweep", *argv])
    try:
        return int(args.func(args) or 0)
    except EmassError as exc:
        print(f"emass: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
