"""`pora bench NAME`: runs `bench/<NAME>_bench.py` (discovered, not listed here).

Each benchmark module exposes `add_arguments(parser)` and `main(args) -> int`, writes JSON
under `bench/results/` and prints a table. Only the chosen module is imported (its options
are parsed once it is chosen, from the words after its name); the others are listed with the
first line of their docstring.
"""

from __future__ import annotations

import argparse
import ast
import importlib
from pathlib import Path
from typing import Any

__all__ = ["discover", "register"]

_HERE = Path(__file__).resolve().parent


def discover() -> dict[str, Path]:
    """Benchmark name -> module file, for every bench/*_bench.py."""
    return {p.stem.removesuffix("_bench"): p for p in sorted(_HERE.glob("*_bench.py"))}


def _summary(path: Path) -> str:
    try:
        doc = ast.get_docstring(ast.parse(path.read_text()))
    except SyntaxError:
        doc = None
    return (doc or f"the {path.stem} benchmark").strip().splitlines()[0]


def register(subparsers: Any) -> None:
    bench = subparsers.add_parser(
        "bench",
        help="run benchmarks (JSON under bench/results/ and a printed table)",
        description="Benchmarks, not tests: each reports medians and p95 after a warm-up, the machine, "
        "and a ratio against a reference measured in the same run. `pora bench NAME --help` for one's options.",
        epilog="benchmarks:\n" + "\n".join(f"  {name:8} {_summary(path)}" for name, path in discover().items()),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    bench.add_argument("benchmark", nargs="?", choices=sorted(discover()), metavar="BENCHMARK")
    # The chosen benchmark's own options are parsed by its parser, built only once it is chosen,
    # so `pora bench risk` never imports the other benchmarks.
    bench.add_argument("options", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)

    def run(args: argparse.Namespace) -> int:
        if args.benchmark is None:
            bench.print_help()
            return 2
        path = discover()[args.benchmark]
        mod = importlib.import_module(f"bench.{path.stem}")
        p = argparse.ArgumentParser(
            prog=f"pora bench {args.benchmark}",
            description=mod.__doc__,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        mod.add_arguments(p)
        code: int = mod.main(p.parse_args(args.options))
        return code

    bench.set_defaults(func=run)
