"""`pora surrogates REQUEST.json`: TTC-1, TTC-2 and density offline, printing the /surrogates body."""

from __future__ import annotations

import argparse

from service.cli.body_command import register_body_command
from service.contract.schemas import SurrogatesRequest

__all__ = ["register"]


def register(sub: argparse._SubParsersAction) -> None:
    register_body_command(
        sub,
        "surrogates",
        "TTC-1, TTC-2 and density offline (prints the /surrogates response)",
        "Read a SurrogatesRequest ('scene', 'candidates', optional 'metrics' of ttc1/ttc2/density and "
        "'horizon_s', default 5) and print the SurrogatesResponse JSON. An infinite TTC is null with "
        "status 'none'; 'overlapping' means 0 now; 'undefined' means nobody else is in the scene.",
        SurrogatesRequest,
        lambda engine, req: engine.surrogates(req),
    )
