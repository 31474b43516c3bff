"""The simulation commands' one error convention: refused input becomes the contract's BadInput.

`pora`'s main prints a BadInput as `pora COMMAND: error: ...` and exits 2, for every subcommand.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

from service.contract.errors import BadInput

__all__ = ["guard"]


def guard(fn: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """The platform's refusals of its input (a bad file, a SUMO tool failing on it) as `BadInput`."""

    def run(args: argparse.Namespace) -> int:
        try:
            return fn(args)
        except BadInput:
            raise
        except (ValueError, FileNotFoundError, KeyError) as exc:
            raise BadInput(str(exc).strip("'\"")) from None
        except RuntimeError as exc:  # a SUMO tool failed on the input
            raise BadInput(str(exc)) from None

    return run
