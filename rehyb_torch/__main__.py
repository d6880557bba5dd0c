"""``python -m rehyb_torch``: where each paper's method lives (modules, experiment script, docs page,
benchmark), from the table in :mod:`rehyb_torch.papers`."""

from __future__ import annotations

import argparse

from rehyb_torch import __version__
from rehyb_torch.papers import PAPERS, SHARED, format_table


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m rehyb_torch", description=__doc__)
    p.parse_args(argv)
    print(f"rehyb-torch {__version__}: where each paper's method lives "
          "(scripts and docs: paths in the repository; titles and equation numbers: docs/references.md)\n")
    print(format_table(PAPERS))
    print("Shared by all of them:\n")
    print(format_table(SHARED))


if __name__ == "__main__":
    main()
