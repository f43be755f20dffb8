"""Command-line helpers shared by the deploy entry points."""

from __future__ import annotations

import argparse


def parser(prog: str, doc: str) -> argparse.ArgumentParser:
    """A parser whose description is the first paragraph of `doc` (a module docstring) and whose epilog is the
    rest, kept as written (usage examples)."""
    head, _, rest = doc.partition("\n\n")
    return argparse.ArgumentParser(prog=prog, description=head, epilog=rest,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
