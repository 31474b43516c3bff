"""schemathesis, all checks, coverage and fuzzing phases, against real servers on loopback: zero failures.

The run is schemathesis' own CLI in a subprocess (its pytest plugin does not load under this pytest),
with the two checks of `schemathesis_hooks.py` and the settings of `schemathesis.toml`, once on a
server without keys (the document then declares no security) and once on a server with keys (the
document declares them, and schemathesis' `ignored_auth` check sends requests without or with wrong
keys and wants a 401). Bounded by `--max-examples` so both runs take about a minute each on 2 cores.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from service.api.server import BackgroundServer
from tests.api.bodies import pora_body

HERE = Path(__file__).parent
ROOT = HERE.parents[1]
MAX_EXAMPLES = 30  # per operation and phase: ~1800 cases per server
KEY = "fuzz-key-1"
RUN = "import sys; from schemathesis.cli import schemathesis; sys.exit(schemathesis())"


def _schemathesis(srv: BackgroundServer, tmp_path: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    assert srv.ports is not None
    env = {**os.environ, "SCHEMATHESIS_HOOKS": "tests.api.schemathesis_hooks", "PYTHONPATH": str(ROOT)}
    cmd = [
        sys.executable,
        "-c",
        RUN,
        "--config-file",
        str(HERE / "schemathesis.toml"),
        "--no-color",
        "run",
        f"{srv.ports.http_url}/openapi.json",
        "--checks",
        "all",
        "--phases",
        "examples,coverage,fuzzing",
        "--max-examples",
        str(MAX_EXAMPLES),
        "--seed",
        "19",
        "--workers",
        "1",
        "--request-timeout",
        "60",
        "--generation-database",
        "none",
        *extra,
    ]
    # cwd: schemathesis writes its report folder there.
    return subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600, check=False)


def _assert_clean(proc: subprocess.CompletedProcess[str]) -> None:
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-6000:]
    assert "passed" in out and "failure" not in out.split("SUMMARY")[-1], out[-3000:]


def test_schemathesis_finds_nothing_with_auth_off(make_server, tmp_path: Path) -> None:
    srv = make_server()
    doc = httpx.get(f"{srv.ports.http_url}/openapi.json").json()
    # No keys configured: the document asks for none (a wrong key is no different from none at all).
    assert "securitySchemes" not in doc.get("components", {})
    assert all("security" not in op for ops in doc["paths"].values() for op in ops.values())
    _assert_clean(_schemathesis(srv, tmp_path))


def test_schemathesis_finds_nothing_with_auth_on(make_server, tmp_path: Path) -> None:
    srv = make_server(api_keys=KEY)
    doc = httpx.get(f"{srv.ports.http_url}/openapi.json").json()
    assert set(doc["components"]["securitySchemes"]) == {"HTTPBearer", "APIKeyHeader"}
    assert doc["paths"]["/pora"]["post"]["security"] == [{"HTTPBearer": []}, {"APIKeyHeader": []}]
    assert "security" not in doc["paths"]["/healthz"]["get"]
    # Both headers carry the right key, so schemathesis' generated (wrong) keys never replace one of ours.
    _assert_clean(
        _schemathesis(srv, tmp_path, "--header", f"X-API-Key: {KEY}", "--header", f"Authorization: Bearer {KEY}")
    )


def test_a_wrong_key_beside_a_right_one_is_refused(make_server) -> None:
    srv = make_server(api_keys=KEY)
    with httpx.Client(base_url=srv.ports.http_url, timeout=30) as c:
        assert c.post("/pora", json=pora_body(1), headers={"X-API-Key": KEY}).status_code == 200
        both = {"X-API-Key": KEY, "Authorization": f"Bearer {KEY}"}
        assert c.post("/pora", json=pora_body(1), headers=both).status_code == 200
        for wrong in ({"Authorization": "Bearer nope"}, {"Authorization": "Basic Zm9vOmJhcg=="}, {"X-API-Key": ""}):
            r = c.post("/pora", json=pora_body(1), headers={"X-API-Key": KEY, **wrong})
            assert r.status_code == 401, (wrong, r.text)
            r = c.get("/models", headers={"Authorization": f"Bearer {KEY}", **wrong})
            assert r.status_code == 401, (wrong, r.text)


@pytest.mark.parametrize("value", ["5e-324", "0.999", "0", "-1", "soon", "nan", "inf"])
def test_a_deadline_under_a_millisecond_is_400_naming_the_header(http: httpx.Client, value: str) -> None:
    for path in ("/pora", "/encode", "/heatmaps", "/surrogates"):
        r = http.post(path, json=pora_body(1), headers={"x-request-timeout-ms": value})
        assert r.status_code == 400, (path, r.text)
        assert [e["field"] for e in r.json()["errors"]] == ["x-request-timeout-ms"]
    assert http.post("/pora", json=pora_body(1), headers={"x-request-timeout-ms": "5000"}).status_code == 200


def test_the_one_of_rule_is_in_the_schema(http: httpx.Client) -> None:
    """Neither and both sources are schema violations, and the server refuses both as the schema says."""
    import jsonschema  # schemathesis' dependency

    doc = http.get("/openapi.json").json()
    # The component with the document's components beside it, so its `#/components/...` references resolve.
    schema = {**doc["components"]["schemas"]["PoraRequest"], "components": doc["components"]}
    body = pora_body(1)  # candidates over t_s 2.1..5.5
    heat = {"resolution_m": 1.0, "rows": 1, "cols": 1, "x_min": 0.0, "y_min": 0.0, "times_s": [2.5, 3.0]}
    heat |= {"encoding": "nested", "data": [[[0.0]], [[0.0]]]}
    dims = {"av": {"length_m": 4.8, "width_m": 1.9}, "participants": {"max_length_m": 4.6, "min_width_m": 1.9}}
    neither = {k: v for k, v in body.items() if k != "scene"}
    both = {**body, "heatmaps": heat, **dims}
    heat_only = {**neither, "heatmaps": heat, **dims}
    heat_no_dims = {**neither, "heatmaps": heat}
    validator = jsonschema.Draft202012Validator(schema)
    assert validator.is_valid(body) and validator.is_valid(heat_only)
    for bad in (neither, both, heat_no_dims):
        assert not validator.is_valid(bad)
        assert http.post("/pora", json=bad).status_code == 422
    assert http.post("/pora", json=heat_only).status_code == 200


def test_numbers_are_numbers_and_unknown_fields_are_refused(http: httpx.Client) -> None:
    body = pora_body(1)
    body["candidates"][0]["states"][0]["x"] = "1.5"  # a string, however numeric, is not a JSON number
    r = http.post("/pora", json=body)
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "candidates[0].states[0].x", r.text
    body = pora_body(1)
    body["candidates"][0]["states"][0]["vx"] = False
    assert http.post("/pora", json=body).status_code == 422
    r = http.post("/pora", json={**pora_body(1), "steps": "3"})
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "steps"
    assert http.post("/pora", json={**pora_body(1), "steps": 6.0}).status_code == 200  # JSON Schema's integer
    r = http.post("/pora", json={**pora_body(1), "colour": "red"})
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "colour", r.text
