"""Every REST endpoint on a real uvicorn server on loopback."""

from __future__ import annotations

import httpx
import numpy as np

from service.contract.schemas import HeatmapsResponse, PoraResponse, SurrogatesResponse
from tests.api.bodies import candidates, heatmaps_body, pora_body, surrogates_body


def test_pora_scores_and_echoes_the_request_id(http: httpx.Client) -> None:
    r = http.post("/pora", json=pora_body(3, request_id="abc"))
    assert r.status_code == 200, r.text
    resp = PoraResponse.model_validate_json(r.content)
    assert resp.request_id == "abc" and resp.model.name == "kinematic"
    assert [c.id for c in resp.results] == ["c0", "c1", "c2"]
    assert resp.best in {"c0", "c1", "c2"}
    for c in resp.results:
        assert 0.0 <= c.score <= 1.0 and len(c.per_step) == 6 and c.decision in {"continue", "abort", "brake"}
    assert {"predict", "pora", "total"} <= set(resp.timing_ms)


def test_surrogates(http: httpx.Client) -> None:
    r = http.post("/surrogates", json=surrogates_body(2))
    assert r.status_code == 200, r.text
    resp = SurrogatesResponse.model_validate_json(r.content)
    for c in resp.results:
        assert c.ttc1 is not None and c.ttc2 is not None and c.density is not None
        assert c.ttc2.status in {"finite", "none", "overlapping", "undefined"}


def test_heatmaps_json_and_png(http: httpx.Client) -> None:
    r = http.post("/heatmaps", json=heatmaps_body(steps=3, dt_s=1.0))
    assert r.status_code == 200, r.text
    hm = HeatmapsResponse.model_validate_json(r.content)
    assert hm.array().shape == (3, 192, 192) and hm.times_s == [3.0, 4.0, 5.0]
    assert float(hm.array().min()) >= 0.0 and float(hm.array().max()) <= 1.0 and np.any(hm.array() > 0.5)
    png = http.post("/heatmaps", json=heatmaps_body(steps=2), headers={"accept": "image/png"})
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert png.content[:8] == b"\x89PNG\r\n\x1a\n" and len(png.content) > 10_000
    with_cands = http.post(
        "/heatmaps", json=heatmaps_body(steps=2, candidates=candidates(3)), headers={"accept": "image/png"}
    )
    assert with_cands.status_code == 200 and with_cands.content != png.content  # the candidates are drawn


def test_encode_is_409_with_the_kinematic_predictor(http: httpx.Client) -> None:
    r = http.post("/encode", json=heatmaps_body())
    assert r.status_code == 409 and "encoder" in r.json()["message"]


def test_health_ready_models_metrics_openapi(http: httpx.Client) -> None:
    assert http.get("/healthz").json() == {"status": "ok"}
    assert http.get("/readyz").status_code == 200
    models = http.get("/models").json()
    assert models["name"] == "kinematic" and models["source"] == "kinematic" and "kinematic" in models["predictors"]
    http.post("/pora", json=pora_body(1))
    text = http.get("/metrics").text
    assert 'pora_requests_total{route="/pora",status="200",transport="rest"}' in text
    assert "pora_request_latency_ms_bucket" in text and "pora_queue_depth" in text
    assert "pora_batch_size_bucket" in text and 'pora_model_info{name="kinematic"' in text
    spec = http.get("/openapi.json").json()
    assert {"/pora", "/surrogates", "/heatmaps", "/encode", "/healthz", "/readyz", "/models"} <= set(spec["paths"])


def test_body_over_the_limit_is_413(make_server) -> None:
    srv = make_server(max_body_bytes=50_000)
    body = pora_body(200)
    with httpx.Client(base_url=srv.ports.http_url, timeout=30) as c:
        r = c.post("/pora", json=body)
        assert r.status_code == 413 and r.json()["limit"] == "max_body_bytes"

        def chunks():  # no Content-Length: the limit is enforced while the body streams in
            data = httpx.Request("POST", "/", json=body).content
            for i in range(0, len(data), 8192):
                yield data[i : i + 8192]

        r = c.post("/pora", content=chunks(), headers={"content-type": "application/json"})
        assert r.status_code == 413
        assert c.post("/pora", json=pora_body(1)).status_code == 200


def test_default_limit_is_16_mib(http: httpx.Client) -> None:
    body = pora_body(1, request_id="x" * (16 * 1024 * 1024))
    r = http.post("/pora", json=body)
    assert r.status_code == 413 and "max_body_bytes=16777216" in r.json()["message"]
    assert http.post("/pora", json=pora_body(1)).status_code == 200
