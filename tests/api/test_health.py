"""The app starts on a run folder, answers health checks, documents itself, and errors are JSON."""

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import Settings, SettingsError


def test_health_is_ok(client):
    response = client.get("/api/health")
    assert response.status_code == 200
    assert response.json() == {"status": "ok"}


def test_openapi_documents_every_endpoint(client):
    assert client.get("/docs").status_code == 200
    spec = client.get("/openapi.json").json()
    assert spec["info"]["title"] == "dipper labelling API" and spec["info"]["version"]
    assert set(spec["paths"]) == {
        "/api/health", "/api/pairs/next", "/api/pairs/{pair_id}", "/api/labels", "/api/labels/{label_id}", "/api/labels/export",
        "/api/segments/{segment_id}", "/api/clips/{clip_name}", "/api/stats",
        "/api/annotators", "/api/annotators/timeline", "/api/annotators/stats", "/api/legend", "/api/events", "/api/viewer", "/api/viewer/pairs/{pair_id}",
    }
    label_in = spec["components"]["schemas"]["LabelIn"]
    assert label_in["properties"]["preference"]["enum"] == ["left", "right", "equal", "skip"]
    assert set(label_in["required"]) == {"pair_id", "annotator", "preference"}
    assert "HTTPBearer" in spec["components"]["securitySchemes"]
    assert "409" in spec["paths"]["/api/labels"]["post"]["responses"]
    assert {"204", "403", "404", "409"} <= set(spec["paths"]["/api/labels/{label_id}"]["delete"]["responses"])
    for admin_only in ("/api/annotators", "/api/annotators/timeline"):
        assert spec["paths"][admin_only]["get"]["security"] == [{"HTTPBearer": []}]


def test_unknown_route_and_method_are_json_4xx(client):
    response = client.get("/api/nothing-here")
    assert response.status_code == 404 and "/docs" in response.json()["detail"]
    response = client.delete("/api/health")
    assert response.status_code == 405 and "DELETE" in response.json()["detail"]


def test_last_resort_handler_answers_json_500(app):
    def boom():
        raise RuntimeError("a bug")

    app.add_api_route("/api/boom", boom)
    with TestClient(app, base_url="http://127.0.0.1", raise_server_exceptions=False) as client:
        response = client.get("/api/boom")
    assert response.status_code == 500
    assert response.headers["content-type"] == "application/json"
    assert "internal error" in response.json()["detail"]
    assert app.state.internal_errors == 1


def test_missing_run_folder_is_refused_with_the_fix(tmp_path):
    with pytest.raises(SettingsError, match="does not exist"):
        create_app(Settings.for_run(tmp_path / "missing", admin_token="x"))
