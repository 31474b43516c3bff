"""Checks loaded by `SCHEMATHESIS_HOOKS` in `test_schemathesis.py`: when a 422 or a 504 is the contract.

JSON Schema cannot state every rule of the contract: timestamps strictly increasing, columns of
equal lengths, the ego among the participants, unique ids, heatmap data of K x rows x cols values,
a candidate spanning the heatmaps' horizon, thresholds in order, predictors the loaded model has,
deployment size limits.
schemathesis' `positive_data_acceptance` is told to accept a 422 (`schemathesis.toml`); this check
takes back that allowance for everything else: a schema-valid body refused for any rule not on
this list fails the run, so a rule the schema could state (the scene-or-heatmaps one-of was one)
must be stated there.

Likewise a 504 is the server keeping a deadline the client set itself (`x-request-timeout-ms`, which
the schema allows down to 1 ms: no route answers that fast): `not_a_server_error` accepts a 504, and
`deadline_answers_keep_the_clients_deadline` takes it back unless the request carried the header and
the answer came no sooner than the deadline it names.
"""

from __future__ import annotations

import re
from typing import Any

import schemathesis

# What a 422 on a schema-valid body may say ("field: message"): each one a cross-field or run-time rule.
INEXPRESSIBLE = [
    re.compile(p)
    for p in (
        r"must be strictly increasing",  # track, candidate and trajectory t_s; heatmap times_s
        r"columns must have equal lengths",  # states as columns (service/contract/state_columns.py)
        r"ego_id .* is not among the participants' ids",
        r"(participant|candidate) ids must be unique",
        r"^heatmaps\.data: ",  # base64 that decodes to K x rows x cols values in [0, 1]
        # A block's base64 decoding to sum(lengths) x 6 finite float64, one length per id (state_block.py).
        r"^(scene\.tracks_block|candidates_block)\.(data|lengths): ",
        r"tracks_block\.ids: must be the participants' ids in their order",
        r"brake_threshold .* must not be below abort_threshold",
        r"exceeds the limit max_",  # deployment limits, configurable per server
        r"^predictor: unknown predictor ",  # the loaded model's predictors
        r"spans t_s .* but must cover the heatmap times",  # a candidate must span the heatmaps' [t_1, t_K]
        r"the learned model predicts .* times must lie in",  # steps x dt_s within the trained horizon
    )
]


@schemathesis.check
def refusals_name_inexpressible_rules(ctx: Any, response: Any, case: Any) -> bool | None:
    """A positive (schema-valid) case answered 422 must name only rules JSON Schema cannot state."""
    meta = case.meta
    if meta is None or not meta.generation.mode.is_positive or response.status_code != 422:
        return None
    errors = response.json().get("errors", [])
    said = [f"{e.get('field')}: {e.get('message')}" for e in errors]
    unexplained = [m for m in said if not any(p.search(m) for p in INEXPRESSIBLE)]
    if unexplained or not errors:
        raise AssertionError(f"a schema-valid body was refused for a rule the schema could state: {unexplained}")
    return None


@schemathesis.check
def deadline_answers_keep_the_clients_deadline(ctx: Any, response: Any, case: Any) -> bool | None:
    """A 504 only for a request whose own deadline header passed before the answer came."""
    if response.status_code != 504:
        return None
    value = response.request.headers.get("x-request-timeout-ms")
    if value is None:
        raise AssertionError("504 without a client deadline: the server's own default deadline passed")
    deadline_s = float(value) / 1e3
    if response.elapsed < deadline_s:
        raise AssertionError(f"504 after {response.elapsed * 1e3:.1f} ms, before the client's deadline of {value} ms")
    return None
